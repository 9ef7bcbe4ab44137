"""Every default and tolerance of the runtime, each with what it means and why.

Modules import from here instead of burying numbers in code.
"""

# --- tiling -------------------------------------------------------------------------
# First-round seeds per patch's worth of points: ceil(overlap * N / patch_size) FPS seeds; coverage rounds follow
# until every point is in a patch, and each point is owned by the patch it is deepest in. 1 would cost 14 % fewer
# patches at 1M points (8,619 against 9,988; the rounds add as many again either way) with the same Chamfer on
# meshes/val (2048 -> 8192: 0.337 against 0.338 x1e-3; 5000 -> 20000: 0.189 against 0.191), but its NUC at the
# largest disks tied midpoint's instead of beating it (docs/benchmarks.md), so 2 stays.
PATCH_OVERLAP = 2.0
# Cell tiling (puup/tiling.py, extract_cells) for models that take wide patches: patches of
# CELL_PATCH_POINTS rows around cells of at most CELL_POINTS, so up to 0.78 of the network's
# outputs are kept (0.45-0.5 with balls); used for clouds of CELL_MIN_POINTS points or more.
# Chosen on the val meshes (docs/benchmarks.md, "Cell tiling").
CELL_PATCH_POINTS = 1024
CELL_POINTS = 800
CELL_MIN_POINTS = 8192
# Each point's nearest points searched for its cell's halo (24 reach ~2.8 spacings; a halo
# of 224 points around an 800-point cell is ~2.4 spacings thick, and a short one is filled).
CELL_HALO_NEIGHBOURS = 24
# Member points whose neighbour lists are built at once (~60 MB of lists at 24 neighbours).
CELL_BLOCK_POINTS = 65_536
# Fewest finite points `puup upsample` accepts: below this a patch has no surface to
# learn from and unit-sphere normalisation is ill-defined.
MIN_POINTS = 16
# Surface projection after each pass (refine.project_to_surface): input neighbours of each new point that
# the local quadric is fitted to. On meshes/val, 8-16 all halve the point-to-surface distance; 10 balances
# protocol A (fewer is better: less smoothing of sharp parts) and B (more is better: random inputs are noisier).
REFINE_NEIGHBOURS = 10
# Largest move of the projection, in units of the point's distance to its nearest input point: a fit that
# would move a point further (across a thin part, off an edge) is clamped, so the step cannot make things worse.
REFINE_MAX_MOVE = 1.0
# Largest weighted RMS residual of the quadric fit (units of the k-th neighbour's distance) at which the
# projection still moves a point. Above it the neighbours are not one smooth sheet (both sides of a thin
# wing or blade, a crease), and projecting pulled points towards the middle. Same tuning set as SPREAD_ITERS:
# CD x1e-3 0.314 with no limit, 0.304 at 0.15, 0.301 at 0.2, 0.307 at 0.25.
# Residuals on a val mesh: median 0.01-0.08, 90th percentile 0.08-0.25.
REFINE_MAX_RESIDUAL = 0.2
# New points projected per chunk (one chunk per core at a time): ~40 MB of working arrays each; 65,536 cost
# 100-200 MB more peak RSS on the scans and was no faster.
REFINE_CHUNK = 16384
# Fewest points (queries of one refinement step) from which the step runs compiled (puup.kernels, numba) rather
# than in numpy. Loading numba and the cached kernels costs a process ~0.6 s once; the kernels save ~2.7 us per
# candidate of the whole refinement (9.65 -> 6.96 s for 1M candidates from 250,000 points, 2 cores), so they pay
# from ~220,000 candidates: a 2,048-point file (8,192 candidates) never loads numba.
KERNEL_MIN_POINTS = 200_000
# refine.nearest_among: a moved point's nearest input, found among its query's k nearest, is trusted only when
# it beats the bound that makes it certain by this relative margin (rounding); else the k-d tree finds it.
NEAREST_MARGIN = 1e-9
# refine.NeighbourTable: each input point's nearest inputs, itself included, that the projections look up
# a candidate's 10 nearest inputs in (`kernels.nearest_in_table`), where that is certain, instead of querying
# the k-d tree. On the 1M-point cloud's 4M candidates, 25 make it certain for 93 % of them (16: 60-64 %, 33:
# 99 %); the table costs 1M x 25 int32 (100 MB) and its query ~1 s more than the 11 the refinement queried anyway.
TABLE_NEIGHBOURS = 25
# kernels.nearest_in_table: how many times a query may move from its seed to a nearer point of the seed's row
# (1 takes the certain share from 51 % to 92 % for the network's outputs from their source points; 2: 93 %).
TABLE_HOPS = 2
# Leaf size of the spreading's k-d tree of the new points: 32 points per leaf instead of scipy's 16 holds 4M
# points in 73 MiB instead of 98 (it is built at the refinement's peak) and queries as fast or faster (0.35 against
# 0.44 s for 500,000 7-nearest queries); the neighbours found are the same.
SPREAD_TREE_LEAF = 32
# Noise estimate of the input (refine.estimate_noise): neighbours of the quadric each sampled point is compared
# with (the refinement's own 10), and how many points are sampled (seeded; all of a smaller cloud).
NOISE_NEIGHBOURS = 10
NOISE_SAMPLE = 4000
# Fewest points for which denoise="auto" estimates the noise (one patch of the bundled model): a cloud of 16
# points on a sphere fits its 10-neighbour quadrics as badly as a noisy one, and would be "denoised" off its shape.
NOISE_MIN_POINTS = 256
# The quantile of the points' offsets from their fits that measures the noise: the best-fitting tenth. Median
# offsets also grow on thin parts and creases (the clean turbine train mesh: median 0.58 spacings, as much as 1 %
# noise elsewhere); its 10th percentile stays 0.03 while 0.5 % noise lifts every train mesh to 0.04-0.09.
NOISE_QUANTILE = 0.1
# The 10th percentile of |N(0, sigma^2)| in units of sigma: turns that quantile into a noise sigma.
NOISE_QUANTILE_PER_SIGMA = 0.126
# Noise ratio (that quantile / median spacing) above which the input is denoised before the network sees it.
# Train meshes, 2048 Poisson-disk points: clean 0.000-0.023 for 39 of the 42 (cheese 0.172, plate_holes and
# round 0.125: see NOISE_MAX_COHERENCE), 0.25 % noise 0.02-0.04 (0.10), 0.5 % 0.04-0.12, 1 % 0.08-0.15.
# Real scans: bunny 0.004, autzen 0.013, table scene 0.009, hippo 0.026, milk 0.040.
NOISE_THRESHOLD = 0.04
# A cloud above NOISE_THRESHOLD is still treated as clean when its neighbours' moves onto their fits go the same
# way: median over sampled points of the mean cosine with their COHERENCE_NEIGHBOURS nearest points' moves above
# NOISE_MAX_COHERENCE (refine.NoiseEstimate.coherence). Clean samples of many-edged CAD meshes reach
# the ratio threshold (train, 2048 points: cheese 0.172, plate_holes 0.125, round 0.125) and denoising them ruined
# them (CD x1e-3 cheese 1.24 -> 3.64, plate_holes 0.27 -> 2.45). Coherence on train, all 42 meshes at 0 / 0.5 / 1 %
# noise: cheese and plate_holes 0.47-0.56 at every level (where no denoising was also 2-3x better in CD); every
# other input 0.35 or less (turbine 0.35, sword 0.33); val at most 0.42 (idler_riser at 1 %), so val is unchanged.
COHERENCE_NEIGHBOURS = 12
NOISE_MAX_COHERENCE = 0.45
# Neighbours of the denoising fit: DENOISE_SCALE x the noise ratio, clipped to [MIN, MAX]. Chosen on 6 train
# meshes (every 4th from the second), 2048 -> 8192 (docs/benchmarks.md): CD x1e-3 at 0.5 % / 1 % noise
# 0.428 / 0.660 at scale 200, 0.344 / 0.613 at 300, 0.401 / 0.671 at 450 (no denoising: 0.444 / 1.165).
DENOISE_SCALE = 300.0
DENOISE_MIN_NEIGHBOURS = 12
DENOISE_MAX_NEIGHBOURS = 64
# With the noise-trained model (NOISY_MODEL_NAME, run on input above NOISE_THRESHOLD) the input is still denoised
# first, with NOISY_DENOISE_SCALE x the noise ratio neighbours clipped to [MIN, MAX] (2.5 x the clean model's: that
# model undoes the rest), moves of at most NOISY_DENOISE_MOVE_SIGMAS and the residual gate DENOISE_RESIDUAL_SIGMAS.
# Chosen on ten train meshes and the six val meshes, 2048 -> 8192 (docs/benchmarks.md, "The noise-trained model"),
# CD x1e-3 train / val at 0.5 % and 1 % (clean model after today's denoising: 0.718 / 0.895, 1.046 / 1.497):
# no denoising 0.593 / -, 1.552 / -; 2 x the neighbours 0.659 / 0.650, 0.904 / 1.303; 2.5 x 0.609 / 0.637,
# 0.912 / 1.251 (best over both splits and levels; as this scale and clip compute k, 0.616 / 0.637, 0.911 /
# 1.252); moves capped at 1 sigma 0.634 / 0.759, 0.920 / 2.528 and at
# 0.5 sigma with 3 x (better uniformity at 0.5 %) 0.554 / 0.959, 1.280 / 3.292: 1 % needs the full moves.
NOISY_DENOISE_SCALE = 750.0
NOISY_DENOISE_MIN_NEIGHBOURS = 30
NOISY_DENOISE_MAX_NEIGHBOURS = 160
NOISY_DENOISE_MOVE_SIGMAS = 2.0
# Largest move of a denoised point, in estimated noise sigmas: a fit across a thin part cannot drag points far.
# Weighted RMS residual of the denoising fit, in noise sigmas, above which a point stays: its neighbours are more
# than one noisy sheet (thin parts, creases). Chosen together on the six train meshes above plus four hard ones
# (angle_block, boot, part, turbine), CD x1e-3 six / hard at 0.5 % and 1 % noise, (move, residual):
# (3, 1.5) 0.340 / 1.276, 0.613 / 1.572; (2, 1.5) 0.337 / 1.274, 0.598 / 1.526; (2, 1.25) 0.326 / 1.051,
# 0.596 / 1.244; (2, 1.1) 0.316 / 0.917, 0.763 / 1.244; (2, 1.0) 0.307 / 0.787, 0.839 / 1.195. A tighter gate
# helps at 0.5 % and hurts at 1 % (where the fits' own residual is ~1 sigma); 1.25 is best over both.
DENOISE_MOVE_SIGMAS = 2.0
DENOISE_RESIDUAL_SIGMAS = 1.25
# Spreading between two projections (refine.spread_points): iterations of the spring step that pushes apart new
# points closer than the target spacing. The network leaves clumps (on the ball mesh the 10th percentile of
# nearest-neighbour distances is 0.3 x an even sampling's), and the holes beside them cost Chamfer distance.
# Tuned on 11 train meshes (every 4th, 2048 -> 8192, v2 model), not on the benchmark's val meshes: CD x1e-3 with
# 0, 2, 3, 4, 6 iterations 0.337, 0.306, 0.303, 0.301, 0.308 (midpoint 0.313). Spreading the raw network output
# instead of projected points gave 0.312: the springs push along the surface only once points are on it.
SPREAD_ITERS = 4
# Fraction of each spring displacement applied per iteration. Same tuning set: 0.5, 0.7, 1.0 gave 0.305, 0.301, 0.305.
SPREAD_STEP = 0.7
# Target spacing in units of 1 / sqrt(output density) (1.0746 is a hexagonal lattice's nearest-neighbour
# distance). Same tuning set: 1.0, 1.1, 1.2 gave 0.306, 0.301, 0.306.
SPREAD_SPACING = 1.1
# Spring iterations between rebuilds of the neighbour lists (distances are recomputed every iteration): points
# move less than a spacing per step, so 2 gave the same CD as 1 on the tuning set and on val (0.301, 0.289) for
# half the k-d tree builds and queries (a third of the spreading time).
SPREAD_REFRESH = 2
# Other new points each point is pushed by (only those nearer than the target spacing push).
SPREAD_NEIGHBOURS = 6
# Input neighbours the local input density is measured over (k / (pi r_k^2)).
SPREAD_DENSITY_NEIGHBOURS = 10
# Input neighbours that define the region a new point may occupy around its nearest input point
# (refine.clamp_to_inputs): it may not lie further out, in any direction, than one of them.
CLAMP_NEIGHBOURS = 8
# Patches per onnxruntime call: measured best on 2 cores (see docs/benchmarks.md).
BATCH_SIZE = 8
# Memory an upsampling needs beyond the loaded model, per candidate point of its largest pass (rate x that
# pass's input points): candidates, patches, the refinement's neighbour lists, the FPS merge, attributes and
# the write. Peak RSS less the ~250 MiB of a loaded model was 169-217 B per candidate at 0.4M-4M candidates
# (docs/benchmarks.md: 321, 581 and 930 MiB); rounded up, so the estimate errs on the side of refusing.
UPSAMPLE_BYTES_PER_CANDIDATE = 250

# --- merging ------------------------------------------------------------------------
# fpsample's bucket FPS tree height: 7 is fastest for ~1e5-1e6 candidates here.
FPS_BUCKET_HEIGHT = 7

# --- numerics -----------------------------------------------------------------------
# Smallest patch radius (in input units) treated as non-degenerate.
MIN_PATCH_RADIUS = 1e-12
# Seed of every random choice when the user gives none, so runs repeat bit for bit.
SEED = 0

# --- model file ---------------------------------------------------------------------
# Metadata format version the exporter writes, and those this runtime reads. Version 2 files have a second
# input, named by the metadata key "row_input": the rows of each patch whose outputs are wanted (docs/model-format.md);
# an older puup refuses them by this number instead of failing on the missing input.
METADATA_FORMAT_VERSION = 2
METADATA_FORMAT_VERSIONS = (1, 2)
# The model bundled in the package.
DEFAULT_MODEL_NAME = "punet_x4.onnx"
# The bundled model for noisy input: the default model fine-tuned with noise augmentation, run on the first pass of
# an input refine.is_noisy calls noisy (puup.pipeline.upsample_points); on noisy clouds it beat the default model
# after denoising, while clean input keeps the default model. Same rate, patch size and metadata.
NOISY_MODEL_NAME = "punet_x4_noisy.onnx"
# Weight precisions a model file may declare (metadata "precision"; files without the key are fp32).
FILE_PRECISIONS = ("fp32", "int8")
# Precisions puup runs a model in (`--precision`): a file's own (fp32, int8), or bf16: an fp32 file through OpenVINO with
# the layers that have weights in bfloat16, and in float32 everything computed from the input points alone (ball
# queries, neighbour distances, interpolation weights, grouping offsets, the copy of xyz the output is added to) and
# the output layer (puup.model.split_for_bf16; issue 13).
PRECISIONS = (*FILE_PRECISIONS, "bf16")
# Devices puup upsample runs on: onnxruntime's CPU provider, or CUDA with the onnxruntime-gpu package.
DEVICES = ("cpu", "cuda")
# Inference engines that run the ONNX file, the default first: onnxruntime (a core dependency, so it always works),
# or OpenVINO's CPU plugin (the openvino extra), which reads the same file and runs it in float32 (issue 13).
ENGINES = ("onnxruntime", "openvino")
# Largest |openvino - onnxruntime| network output (patch radius 1) at which the two engines count as giving the same
# outputs: both sum in float32, in other orders. Measured at most 1.3e-7 (about one float32 step near 1) on the probe
# patch and random FPS-ordered sheets; 1e-5 leaves room for other CPUs' kernels. Where neighbour distances tie within
# rounding (a depth-quantised scan: examples/milk.pcd) a few rows go the other way at the ball radius or the k-th
# neighbour: 27 of 126,976 rows, up to 0.016 (onnxruntime against the torch network itself: 226 rows, up to 0.025).
ENGINE_TOLERANCE = 1e-5

# --- metrics ------------------------------------------------------------------------
# NUC disk areas as fractions of the surface area: PU-Net's Table 1 columns (0.2 ... 1.2 %).
NUC_P_VALUES = (0.002, 0.004, 0.006, 0.008, 0.010, 0.012)
# NUC disks per shape: PU-GAN/PU-GCN evaluate.py read 1000 disks per shape (sample_number).
NUC_DISKS = 1000
# Steiner points on mesh edges are at most (smallest disk radius / this) apart. With 12
# (and the next line) NUC is within 0.9 % of a 2.7x denser graph on every val mesh
# (docs/metrics.md); 8 doubles the worst NUC error, 16 costs ~1.5x the time.
GEODESIC_SEGMENTS_PER_RADIUS = 12
# Every mesh edge is cut into at least this many segments, even short ones: with vertices
# only (1), graph paths zig-zag and overestimate geodesics by up to 15 %; the error falls
# as 1/segments^2 (8: ~0.1 % median) while the graph grows as segments^2.
GEODESIC_MIN_EDGE_SEGMENTS = 8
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
# `puup eval` warns when the prediction's bounding-box diagonal is more than this factor larger or smaller than
# the mesh's, or its centre more than one mesh diagonal away: P2F is in mesh units, so a prediction in other units
# (mm against m) or another frame scores a meaningless number (a 1000x prediction printed P2F 999; issue 15).
EVAL_SCALE_WARNING = 10.0
# Display scales of the papers' tables: PU-Net prints deviation in 1e-2, PU-GAN/PU-GCN
# print CD, HD and P2F in 1e-3.
DEVIATION_DISPLAY_SCALE = 1e2
CD_HD_P2F_DISPLAY_SCALE = 1e3

# --- reconstruction -----------------------------------------------------------------
# Poisson octree depth: depth 9 resolves 1/512 of the reconstruction cube, finer than the
# spacing of 2048-32768-point clouds of one object; deeper levels only add time and noise.
POISSON_DEPTH = 9
# Deepest octree accepted: every level multiplies memory and time by up to 4-8x, and
# depth 12 already needs gigabytes on a 10^6-point scan.
POISSON_MAX_DEPTH = 12
# Reconstruction cube = this x the points' bounding cube: PoissonRecon's default, so the
# surface is not clipped where it reaches the cube's faces.
POISSON_SCALE = 1.1
# Fraction of the Poisson vertices with the lowest sample density removed afterwards:
# they are where the surface was extrapolated far from any point (bubbles over holes
# and open boundaries); 0 disables trimming.
TRIM_QUANTILE = 0.01
# Neighbours in the Riemannian graph along which normal orientation is propagated
# (open3d's orient_normals_consistent_tangent_plane k). Issue 5 suggested 100, but on the
# val meshes k = 15 gives far higher F-scores (mean 0.79 vs 0.67 from 2048 points, 0.99
# vs 0.80 from 8192, depth 8): a 100-neighbour graph bridges thin parts and flips them.
ORIENT_K = 15
# Neighbours whose covariance gives each estimated normal (PCA plane fit): 30 averages
# out 1 % noise and stays local on 2048-point shapes.
NORMAL_K = 30
# ... and none farther than this many median nearest-neighbour spacings, so a sparse
# point's neighbourhood does not bridge a gap to another part of the surface.
NORMAL_RADIUS_SPACINGS = 10.0
# A cloud whose bounding-box centre lies farther from the origin than this many bounding-box diagonals is moved
# to the origin for normals and Poisson, and its mesh moved back: a unit sphere at 10^6 meshed with radius errors
# of 0.72-1.26 in place (0.997-1.006 at the origin; issue 15), as orientation and Poisson lose precision there.
# Closer in, float32 rounding (~6e-8 x the distance) stays below 1e-5 of the extent, and such clouds keep
# exactly the mesh they had.
RECONSTRUCT_CENTRE_DIAGONALS = 100.0
# Fewest finite points `puup reconstruct` accepts: below this Poisson has too few
# samples to fit an indicator function and normals have too few neighbours.
RECONSTRUCT_MIN_POINTS = 100
# Points are collinear when the second principal extent (singular value) is below this
# fraction of the first: no surface can be fitted through a line.
COLLINEAR_TOLERANCE = 1e-4
# The orientation fallback treats a cloud as flat when its third principal extent is
# below this fraction of its first, and then aligns normals with the thinnest axis.
FLAT_TOLERANCE = 0.05
# Connected pieces with less than this fraction of the largest piece's area are removed
# after trimming: they are Poisson's small floating blobs, never real parts of a shape.
MIN_PIECE_FRACTION = 0.01
# F-score threshold of the reconstruction benchmark, a fraction of the true mesh's
# bounding-box diagonal: 1 % is about half the spacing of a 2048-point input of a
# unit-sphere shape, so a score near 1 needs detail finer than the input alone resolves.
FSCORE_THRESHOLD = 0.01
# Threads of open3d's Poisson solver: its multi-threaded reduction sums in a varying
# order, so only 1 thread gives the same mesh bit for bit on every run (~1.3x slower).
POISSON_THREADS = 1

# --- chunked mode (puup.chunks) -------------------------------------------------------
# Input points above which `puup upsample` switches to chunks by itself (with a note on stderr): the whole-cloud
# path peaks at ~930 MiB per 1M input points at x4 (docs/benchmarks.md, issue 6), so 4M is ~3.7 GiB, which fits an
# 8 GiB machine beside other work; above it peak memory would keep growing with the input.
CHUNK_POINT_BUDGET = 4_000_000
# Input points per chunk core when --chunk-size is not given: a task on 250k points (plus its halo) peaks near
# 400 MiB, so a few workers fit on any machine, and there are enough chunks to keep them busy.
CHUNK_TARGET_POINTS = 250_000
# Default --buffer in patch radii (the median distance from a point to its patch_size-th neighbour): the issue's
# "at least one patch radius". On autzen_trim.las (issue 12 protocol, 12 chunks of 300 m, seeds 0-2) 1 radius gave
# Chamfer 4.826-4.853 against the whole cloud's 4.816-4.841 and no seam (docs/benchmarks.md); 2 radii (which would
# hold the whole of every core point's owner patch) gave 4.882-4.925, 1.2-2.0 % worse for 1.3-1.9x the time.
CHUNK_BUFFER_RADII = 1.0
# Chunks are cut over XY (columns through the whole height) when the cloud's z extent is at most this fraction of
# its larger xy extent, as in airborne and street LiDAR; LAS/LAZ input always is. Otherwise over XYZ.
CHUNK_FLAT_RATIO = 0.25
# Rows per block of every streaming pass (reading, sorting by cell, merging): ~40 MB of x y z and attributes.
CHUNK_READ_POINTS = 1 << 20
# Most grid cells accepted (8 bytes of offsets each): more means --chunk-size was given in the wrong units.
CHUNK_MAX_CELLS = 10_000_000
# The default buffer's patch radius is measured on this many points of each of this many cells.
CHUNK_RADIUS_CELLS = 8
CHUNK_RADIUS_POINTS = 256
# Retries of a chunk task that raised; a task whose worker died is rescheduled by Dask itself (up to its
# distributed.scheduler.allowed-failures, 3 by default).
CHUNK_RETRIES = 2
# Seconds to wait for the --scheduler to answer, and for it to have a worker.
CHUNK_SCHEDULER_TIMEOUT_S = 5.0
