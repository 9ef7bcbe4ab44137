"""puup: point cloud upsampling with PU-Net, on the CPU, through onnxruntime.

The runtime needs numpy, scipy, onnxruntime and (lazily) open3d; it never imports torch.
The Python API (docs/api.md) is what the ``puup`` command runs:

    import puup
    dense = puup.upsample(points)          # (N, 3) array, open3d PointCloud or path -> Upsampled
    up = puup.Upsampler()                  # one model session for many clouds
    puup.upsample_file("scan.ply")         # -> scan_x4.ply
    puup.reconstruct("scan_x4.ply")        # -> scan_x4_mesh.ply
    puup.evaluate(dense.points, mesh="truth.off")
"""

from puup.api import Upsampled, UpsampledFile, Upsampler, evaluate, reconstruct, upsample, upsample_file
from puup.errors import InputError, PuupError

__version__ = "0.1.0"

__all__ = [
    "InputError", "PuupError", "Upsampled", "UpsampledFile", "Upsampler",
    "evaluate", "reconstruct", "upsample", "upsample_file", "__version__",
]
