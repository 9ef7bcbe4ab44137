"""puup: point cloud upsampling with PU-Net, on the CPU, through onnxruntime.

The runtime needs numpy, scipy, onnxruntime and (lazily) open3d; it never imports torch.
"""

__version__ = "0.1.0"
