"""Every default and tolerance of the runtime, each with what it means and why.

Modules import from here instead of burying numbers in code.
"""

# --- tiling -------------------------------------------------------------------------
# Average number of patches covering each input point: 2 gives every point a patch in
# which it is not at the rim, so seams get network output from an interior view.
PATCH_OVERLAP = 2.0
# Fewest finite points `puup upsample` accepts: below this a patch has no surface to
# learn from and unit-sphere normalisation is ill-defined.
MIN_POINTS = 16
# Patches per onnxruntime call: measured best on 2 cores (see docs/benchmarks.md).
BATCH_SIZE = 8

# --- merging ------------------------------------------------------------------------
# fpsample's bucket FPS tree height: 7 is fastest for ~1e5-1e6 candidates here.
FPS_BUCKET_HEIGHT = 7

# --- numerics -----------------------------------------------------------------------
# Smallest patch radius (in input units) treated as non-degenerate.
MIN_PATCH_RADIUS = 1e-12
# Seed of every random choice when the user gives none, so runs repeat bit for bit.
SEED = 0

# --- model file ---------------------------------------------------------------------
# Metadata format version this runtime writes and reads.
METADATA_FORMAT_VERSION = 1
# The model bundled in the package.
DEFAULT_MODEL_NAME = "punet_x4.onnx"
