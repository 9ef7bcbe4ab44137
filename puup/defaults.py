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

# --- metrics ------------------------------------------------------------------------
# NUC disk areas as fractions of the surface area: PU-Net's Table 1 columns (0.2 ... 1.2 %).
NUC_P_VALUES = (0.002, 0.004, 0.006, 0.008, 0.010, 0.012)
# NUC disks per shape: PU-Net and PU-GAN's evaluation code both place 1000.
NUC_DISKS = 1000
# Steiner points on mesh edges are at most (smallest disk radius / this) apart: 4 keeps the
# geodesic error under 0.5 % on the test surfaces (docs/metrics.md), and graphs small.
GEODESIC_SEGMENTS_PER_RADIUS = 4
# Every mesh edge is cut into at least this many segments, even short ones: with vertices
# only (1), graph paths zig-zag and overestimate geodesics by up to 15 %; 4 gives < 1 %.
GEODESIC_MIN_EDGE_SEGMENTS = 4
# Dijkstra stops this many Steiner spacings past the largest disk radius, so the entry
# point of a target's face is found even when it lies a little beyond the radius.
GEODESIC_LIMIT_SPACINGS = 2.0
# Disk centres per Dijkstra call: bounds the (batch, graph nodes) float64 distance block.
GEODESIC_BATCH = 32
# Largest Steiner graph built (undirected edges, ~24 bytes each): refuse rather than swap.
GEODESIC_MAX_GRAPH_EDGES = 20_000_000
# Largest point set matched exactly for EMD (dense cost matrix: 4096^2 float64 = 128 MiB,
# ~2.5 s); larger sets get the exact EMD of seeded random subsets of this size, labelled.
EMD_EXACT_LIMIT = 4096
# Display scales of the papers' tables: PU-Net prints deviation in 1e-2, PU-GAN/PU-GCN
# print CD, HD and P2F in 1e-3.
DEVIATION_DISPLAY_SCALE = 1e2
CD_HD_P2F_DISPLAY_SCALE = 1e3
# File suffixes `puup eval` pairs in folders (point sets; meshes are io.MESH_SUFFIXES).
EVAL_POINT_SUFFIXES = (".xyz", ".txt", ".pts", ".ply", ".pcd")
