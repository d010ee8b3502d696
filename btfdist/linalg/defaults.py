"""The numerical defaults of the block method and the values each knob accepts, in one place.

Every layer takes them from here: :data:`btfdist.config.OPTIONS` (and through it the CLI, the config files
and :class:`btfdist.BlockPCA`), :func:`btfdist.linalg.block_pca` and the kernels' signatures. They were
chosen from the trade-off sweeps (``benchmarks/results/tradeoff-cpu.md`` and, end to end on a GPU,
``gpu-knobs-h200.md``): 7 iterations with 20 oversampled columns are on both fronts. The stopping rule is
off by default: on the GPU its per-iteration check (a small SVD and a device sync) cost more than the
iterations it saved.
"""

#: EM-PCA iterations per block (the cap when a tolerance is set).
ITERS = 7
#: Stopping tolerance (sine of the largest principal angle between iterates); None runs every iteration.
TOL = None
#: Extra columns per block: blocks hand ``k + OVERSAMPLE`` components to the merges.
OVERSAMPLE = 20
#: Per-block solver.
SOLVER = "em"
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
