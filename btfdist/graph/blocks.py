"""Column blocks made of whole store chunks: rectangles of (y, x) tiles, and how wide they may be."""

from __future__ import annotations

from dataclasses import dataclass
from itertools import accumulate


@dataclass(frozen=True)
class Block:
    """A rectangle of whole chunks in texel space; its columns are its texels in (y, x) C order.

    Parameters
    ----------
    index : int
        Position in the plan (seeds the block's random start).
    y, x : slice
        Texel ranges, on chunk boundaries.
    """

    index: int
    y: slice
    x: slice

    @property
    def n_columns(self) -> int:
        return (self.y.stop - self.y.start) * (self.x.stop - self.x.start)

    def label(self) -> str:
        """The block as messages name it: ``block 3 (y 0:16, x 16:32)``.

        Returns
        -------
        str
        """
        return f"block {self.index} (y {self.y.start}:{self.y.stop}, x {self.x.start}:{self.x.stop})"


def _edges(sizes):
    return [0, *accumulate(sizes)]


def plan_blocks(y_chunks, x_chunks, block_cols: int) -> list[Block]:
    """Group whole chunks into blocks of at most ``block_cols`` texels (at least one chunk each).

    Whole bands of tile rows are grouped while they fit, so blocks are contiguous ranges of matrix
    columns whenever possible; when one band is too wide, each band is cut into the same groups of tile
    columns, so that the blocks form a grid (needed to reassemble V).

    Parameters
    ----------
    y_chunks, x_chunks : sequence of int
        Chunk sizes along y and x (as in ``dask.array.Array.chunks``).
    block_cols : int
        Largest block, in texels.

    Returns
    -------
    list of Block
        Covering every texel once, numbered in order.

    Examples
    --------
    Four 8 x 8 tiles of a 16 x 16 image, at most 128 texels a block: one band of tile rows each.

    >>> [b.label() for b in plan_blocks([8, 8], [8, 8], 128)]
    ['block 0 (y 0:8, x 0:16)', 'block 1 (y 8:16, x 0:16)']
    """
    if block_cols < 1:
        raise ValueError(f"block_cols must be positive, got {block_cols}")
    ye, xe = _edges(y_chunks), _edges(x_chunks)
    width = xe[-1]
    blocks: list[Block] = []
    if max(y_chunks) * width <= block_cols:
        start = 0
        while start < len(y_chunks):
            stop = start + 1
            while stop < len(y_chunks) and (ye[stop + 1] - ye[start]) * width <= block_cols:
                stop += 1
            blocks.append(Block(len(blocks), slice(ye[start], ye[stop]), slice(0, width)))
            start = stop
        return blocks
    # Bands too wide: cut x into groups of tiles that fit with the tallest band.
    tallest = max(y_chunks)
    groups = []
    start = 0
    while start < len(x_chunks):
        stop = start + 1
        while stop < len(x_chunks) and (xe[stop + 1] - xe[start]) * tallest <= block_cols:
            stop += 1
        groups.append(slice(xe[start], xe[stop]))
        start = stop
    for i in range(len(y_chunks)):
        for xs in groups:
            blocks.append(Block(len(blocks), slice(ye[i], ye[i + 1]), xs))
    return blocks


def block_grid(blocks: list[Block]) -> list[list[Block]]:
    """Blocks arranged as rows of equal y range (the layout ``dask.array.block`` needs).

    Parameters
    ----------
    blocks : list of Block
        A plan of :func:`plan_blocks`.

    Returns
    -------
    list of list of Block
        Rows by y, each sorted by x.
    """
    rows: dict[tuple[int, int], list[Block]] = {}
    for b in blocks:
        rows.setdefault((b.y.start, b.y.stop), []).append(b)
    return [sorted(row, key=lambda b: b.x.start) for _, row in sorted(rows.items())]


# --------------------------------------------------------------------------------------------------------
# block planning: how many texels a block may hold

# Per-task working set, in copies of the block: the chunks dask holds, their concatenation and the
# centred block, plus a copy's worth of slack for float16 stores and small temporaries (host); on a GPU the
# block, the centred block and a slack copy.
HOST_COPIES = 4
GPU_COPIES = 3
MEMORY_FRACTION = 0.5
# evaluate's task holds the float32 block, its float64 copy, the float64 reconstruction, their difference and
# its square (4 + 4 * 8 bytes per value), plus slack: 40 bytes per value of the block.
EVALUATE_BYTES_PER_VALUE = 40


def auto_block_columns(m: int, k: int, itemsize: int, host_memory: float | None, threads: int = 1,
                       gpu_memory: float | None = None, *, n_columns: int | None = None,
                       total_threads: int | None = None, host_available: float | None = None,
                       copies: float = HOST_COPIES) -> int:
    """Texel columns per block so that ``threads`` concurrent blocks fit a worker's memory and, where the
    data allows it, every thread of the cluster gets a block.

    Parameters
    ----------
    m : int
        Rows of the matrix (view x light x channel).
    k : int
        Components; never fewer than 2k columns, where EM-PCA's costs would be dominated by overheads.
    itemsize : int
        Bytes per value of the block as the tasks hold it.
    host_memory : float or None
        A worker's memory limit in bytes; half of it goes to blocks (the rest is Dask's headroom, the merges'
        m x 2k factors and the network buffers). None: no limit.
    threads : int
        Tasks a worker runs at once (they share its memory).
    gpu_memory : float, optional
        A worker's GPU memory in bytes (GPU blocks hold :data:`GPU_COPIES` copies).
    n_columns, total_threads : int, optional
        Columns of the whole matrix and threads of the whole cluster: blocks are at most
        ``n_columns // total_threads`` wide, so there are at least as many blocks as threads.
    host_available : float, optional
        Bytes a worker's tasks may add before distributed pauses it (its pause threshold less what its
        process holds already); the budget never exceeds it.
    copies : float
        Copies of the block one task holds (:data:`HOST_COPIES` for compress).

    Returns
    -------
    int
        Texel columns per block, at least ``2 * k``.

    Examples
    --------
    A 1.1 GB float32 store (m = 19683 rows, n = 118 x 118 = 13924 texels) on a 2-core laptop's default
    LocalCluster (2 workers x 1 thread, 16 GiB each): memory alone allows one block of every texel, no
    parallelism; with the cluster's threads counted there are two blocks.

    >>> auto_block_columns(19683, 32, 4, 16 * 2**30)
    27275
    >>> auto_block_columns(19683, 32, 4, 16 * 2**30, n_columns=13924, total_threads=2)
    6962

    With 600 MiB workers, memory is the bound; one that already uses 200 MiB of it before the 80 % pause
    threshold leaves 280 MiB for its tasks:

    >>> auto_block_columns(19683, 32, 4, 600 * 2**20, n_columns=13924, total_threads=2)
    998
    >>> auto_block_columns(19683, 32, 4, 600 * 2**20, n_columns=13924, total_threads=2,
    ...                    host_available=0.8 * 600 * 2**20 - 200 * 2**20)
    932
    """
    budgets = []
    if host_memory:
        per_worker = MEMORY_FRACTION * host_memory
        if host_available is not None:
            per_worker = min(per_worker, host_available)
        budgets.append(per_worker / max(threads, 1) / (copies * m * itemsize))
    if gpu_memory:   # the worker's threads share its one GPU
        budgets.append(MEMORY_FRACTION * gpu_memory / max(threads, 1) / (GPU_COPIES * m * itemsize))
    cols = int(min(budgets)) if budgets else 65536
    if n_columns and total_threads and total_threads > 1:
        cols = min(cols, max(n_columns // total_threads, 1))
    return max(cols, 2 * k)


def balanced_block_columns(y_chunks, x_chunks, max_cols: int, threads: int, *, min_cols: int = 1) -> int:
    """The narrowest block width at most ``max_cols`` whose plan has no more blocks than the busier of
    ``threads`` and the plan at ``max_cols``: as few blocks as the memory and the threads need, as even as
    whole chunks allow.

    Blocks are whole chunks (:func:`plan_blocks` fills each greedily up to the width). When the width is the
    data split evenly among the threads (:func:`auto_block_columns`) but chunks do not divide it, the greedy
    fill leaves an extra, small block: four chunks of 20, 20, 20 and 4 rows at a width of 32 rows give blocks
    of 20, 20 and 24 rows, so one of two workers runs 44 rows and the merge tree gains a level. The
    narrowest width for at most two blocks is 40 rows: blocks of 40 and 24, one merge. (The smallest width
    whose greedy plan has at most g blocks is the least possible largest block of any plan of g contiguous
    blocks, the classic linear-partition bound, found by bisection since the count only falls as the width
    grows.)

    Parameters
    ----------
    y_chunks, x_chunks : sequence of int
        Chunk sizes along y and x.
    max_cols : int
        The widest block the memory allows.
    threads : int
        Tasks the cluster runs at once.
    min_cols : int, default 1
        The narrowest block worth making (2k: :func:`auto_block_columns`).

    Returns
    -------
    int
        A width between ``min_cols`` and ``max_cols`` (``max_cols`` where it is below ``min_cols``).

    Examples
    --------
    >>> balanced_block_columns([20, 20, 20, 4], [64], 64 * 64, threads=2) // 64
    40
    >>> [b.n_columns // 64 for b in plan_blocks([20, 20, 20, 4], [64], 40 * 64)]
    [40, 24]
    >>> balanced_block_columns([20, 20, 20, 4], [64], 30 * 64, threads=2) // 64   # memory allows 30 rows
    24
    """
    def count(cols):
        return len(plan_blocks(y_chunks, x_chunks, cols))

    target = max(int(threads), count(max_cols))
    low, high = max(int(min_cols), 1), int(max_cols)
    if low >= high:
        return high
    while low < high:
        mid = (low + high) // 2
        if count(mid) <= target:
            high = mid
        else:
            low = mid + 1
    return high


# --------------------------------------------------------------------------------------------------------
# one read: whether the blocks may stay in the workers' memory between pass 1 and pass 2

#: Share of a GPU's memory that the kept blocks and the tasks' working copies may fill. Nothing spills
#: CuPy's device memory behind its back, and CuPy's pool holds freed buffers for reuse, so the rest is left to
#: the pool's rounding and fragmentation, cuBLAS/cuSOLVER workspaces and the merges' m x 2k factors.
KEEP_DEVICE_FRACTION = 0.7
#: Working copies of a block a task holds besides the kept block itself: the centred copy and a copy's worth
#: of slack on a GPU; on the host also the chunks dask hands the reading task (zarr reader).
KEEP_DEVICE_COPIES = GPU_COPIES - 1
KEEP_HOST_COPIES = HOST_COPIES - 1
KEEP_MODES = ("auto", "always", "never")


@dataclass(frozen=True)
class KeepPlan:
    """Whether a run keeps its blocks in the workers' memory between the passes (one read), and why.

    Parameters
    ----------
    keep : bool
        Keep them: pass 2 projects the blocks pass 1 read, and the store is read once.
    where : {"device", "host"}
        The memory they stay in: GPU memory (CuPy blocks) or the worker process (NumPy blocks).
    kept_bytes : int
        Bytes of blocks the fullest worker holds, the blocks spread evenly over the workers.
    working_bytes : int
        Bytes its running tasks add: threads x working copies x the largest block.
    budget_bytes : int
        What the rule allows: the fraction x the worker's memory (0 when unknown).
    mode : {"auto", "always", "never"}
        The ``keep-blocks`` option.
    reason : str
        The rule's verdict in words (recorded in the output's attrs).
    """

    keep: bool
    where: str
    kept_bytes: int
    working_bytes: int
    budget_bytes: int
    mode: str
    reason: str

    def record(self) -> dict:
        """The plan as an output's attrs record it (``parameters["one_read"]``).

        Returns
        -------
        dict
        """
        return {"kept": self.keep, "where": self.where, "kept_bytes": self.kept_bytes,
                "working_bytes": self.working_bytes, "budget_bytes": self.budget_bytes, "mode": self.mode,
                "reason": self.reason}


def plan_keep(block_bytes, *, workers: int, threads: int, memory: float | None, device: bool,
              fraction: float = KEEP_DEVICE_FRACTION, mode: str = "auto") -> KeepPlan:
    """The one-read rule: keep the blocks between the passes when they fit with the tasks' working copies.

    Kept, the fullest worker holds ``ceil(blocks / workers)`` of the largest blocks; its ``threads`` running
    tasks add :data:`KEEP_DEVICE_COPIES` (GPU) or :data:`KEEP_HOST_COPIES` (host) copies of the largest
    block each. The blocks are kept when that sum is at most ``fraction`` of the worker's memory (on a GPU:
    its card's memory, shared among the workers on the card; on the host: the worker's memory limit), else
    the store is read a second time.

    Parameters
    ----------
    block_bytes : sequence of int
        Bytes of each block as the tasks hold it (columns x rows x the compute dtype's size).
    workers : int
        Workers of the cluster.
    threads : int
        Tasks a worker runs at once.
    memory : float or None
        Memory of one worker for its blocks (None: unknown, never kept in "auto").
    device : bool
        CuPy blocks (GPU memory) rather than NumPy blocks (host memory).
    fraction : float, default :data:`KEEP_DEVICE_FRACTION`
        Share of ``memory`` allowed (the host's: distributed's spill threshold,
        :func:`btfdist.runtime.resources.keep_fraction`).
    mode : {"auto", "always", "never"}, default "auto"
        "always" keeps whatever the rule says (a GPU then runs out of memory, a host worker spills to disk
        where it does not fit); "never" reads twice.

    Returns
    -------
    KeepPlan

    Examples
    --------
    The seed-size store (27075 x 262144 float32, 28.4 GB) in 5 blocks on one 80 GB GPU worker of 2 threads:
    28.4 GB kept and 2 x 2 x 6.2 GB of working copies fit 70 % of the card.

    >>> plan = plan_keep([int(28.39e9 // 5)] * 5, workers=1, threads=2, memory=85e9, device=True)
    >>> plan.keep, plan.reason
    (True, 'kept in GPU memory: 26.44 GiB of blocks + 21.15 GiB of working copies <= 70% of 79.16 GiB')
    >>> plan_keep([int(28.39e9 // 5)] * 5, workers=1, threads=2, memory=40e9, device=True).keep
    False
    """
    if mode not in KEEP_MODES:
        raise ValueError(f"keep_blocks must be one of {', '.join(KEEP_MODES)}, got {mode!r}")
    sizes = sorted((int(b) for b in block_bytes), reverse=True)
    per_worker = -(-len(sizes) // max(int(workers), 1))
    kept = sum(sizes[:per_worker])
    copies = KEEP_DEVICE_COPIES if device else KEEP_HOST_COPIES
    working = int(max(threads, 1) * copies * (sizes[0] if sizes else 0))
    budget = int(fraction * memory) if memory else 0
    where = "device" if device else "host"
    place = "GPU memory" if device else "worker memory"
    from dask.utils import format_bytes

    amounts = f"{format_bytes(kept)} of blocks + {format_bytes(working)} of working copies"
    share = f"{fraction:.0%} of {format_bytes(memory)}" if memory else "an unknown memory size"
    if mode == "never":
        return KeepPlan(False, where, kept, working, budget, mode, "read twice: keep-blocks is 'never'")
    fits = bool(memory) and kept + working <= budget
    if mode == "always":
        verdict = "within" if fits else "beyond"
        return KeepPlan(True, where, kept, working, budget, mode,
                        f"kept in {place} (keep-blocks 'always'): {amounts}, {verdict} {share}")
    if fits:
        return KeepPlan(True, where, kept, working, budget, mode, f"kept in {place}: {amounts} <= {share}")
    return KeepPlan(False, where, kept, working, budget, mode,
                    f"read twice: {amounts} > {share}" if memory else
                    f"read twice: the workers' memory is not limited, so the rule cannot tell that {amounts} fit")


def keep_block_columns(total_bytes: float, bytes_per_column: float, *, workers: int, threads: int,
                       memory: float, device: bool, fraction: float = KEEP_DEVICE_FRACTION) -> int:
    """Widest block for which :func:`plan_keep` would keep all blocks (0 when none would do).

    Each worker keeps about ``total / workers`` and one block more (the blocks do not divide evenly), and its
    threads hold their working copies.

    Parameters
    ----------
    total_bytes : float
        Bytes of the whole matrix as the tasks hold it.
    bytes_per_column : float
        Bytes of one column (rows x the compute dtype's size).
    workers, threads : int
        As in :func:`plan_keep`.
    memory : float
        As in :func:`plan_keep`.
    device : bool
        As in :func:`plan_keep`.
    fraction : float
        As in :func:`plan_keep`.

    Returns
    -------
    int
        Texel columns, or 0 when even the data alone does not fit.

    Examples
    --------
    >>> keep_block_columns(28.39e9, 27075 * 4, workers=1, threads=2, memory=60e9, device=True)
    25133
    """
    copies = KEEP_DEVICE_COPIES if device else KEEP_HOST_COPIES
    room = fraction * memory - total_bytes / max(int(workers), 1)
    return max(int(room / ((max(threads, 1) * copies + 1) * bytes_per_column)), 0)
