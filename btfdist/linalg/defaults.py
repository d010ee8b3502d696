"""The numerical defaults of the block method and the values each knob accepts, in one place.

Every layer takes them from here: :data:`btfdist.config.OPTIONS` (and through it the CLI, the config files
and :class:`btfdist.BlockPCA`), :func:`btfdist.linalg.block_pca` and the kernels' signatures. They were
chosen from the trade-off sweeps (``benchmarks/results/tradeoff-cpu.md`` and, end to end on a GPU,
``gpu-knobs-h200.md``) and the laptop benchmark (``laptop-cpu.md``): the randomized range finder with 3
QR-normalized power iterations and 20 oversampled columns, 8 block-sized products per block where EM-PCA
with 7 iterations took 15. On the laptop stores (synthetic BTFs, 0.3 and 1.3 GB, k = 32) it is as close to
the exact fit as EM with 7 (within 0.01 % of it, where dask's svd_compressed at q = 2 is 0.21 % above); on
the sweep's hard cases (flat spectra, noise) its mean excess is 0.085 % against EM-7's 0.051 % and
svd_compressed q = 2's 0.23 % (``docs/knobs.md``). Oversampling matters more than iterations: each block's
truncation at k + P before the merges is what is left. The stopping rule is off by default: on the GPU its
per-iteration check (a small SVD and a device sync) cost more than the iterations it saved.
"""

#: Subspace iterations per block (the cap when a tolerance is set).
ITERS = 3
#: Stopping tolerance (sine of the largest principal angle between iterates); None runs every iteration.
TOL = None
#: Extra columns per block: blocks hand ``k + OVERSAMPLE`` components to the merges.
OVERSAMPLE = 20
#: Per-block solver.
SOLVER = "randomized"
#: How V is made: a second pass projecting the data on U, or in one pass.
V = "projection"
#: Merge order.
MERGE = "tree"
#: Children per node of the merge tree.
SPLIT_EVERY = 2
#: Seed of the random starts (each block's start is drawn from it and the block index).
SEED = 0
#: Dtype of the large products.
DTYPE = "float32"
#: Columns per block of the in-memory driver when neither a width nor a count is given.
BLOCK_COLS = 16384
#: Cap on LocalPCA's rounds of k-means and of Mueller's iteration.
CLUSTER_ITERS = 20

SOLVERS = ("em", "randomized", "exact")
V_MODES = ("projection", "one-pass")
MERGE_ORDERS = ("tree", "sequential")
COMPUTE_DTYPES = ("float32", "float64")
