"""Column blocks made of whole store chunks: rectangles of (y, x) tiles."""

from __future__ import annotations

from dataclasses import dataclass
from itertools import accumulate


@dataclass(frozen=True)
class Block:
    """A rectangle of whole chunks in texel space; its columns are its texels in (y, x) C order."""

    index: int
    y: slice
    x: slice

    @property
    def n_columns(self) -> int:
        return (self.y.stop - self.y.start) * (self.x.stop - self.x.start)

    def label(self) -> str:
        return f"block {self.index} (y {self.y.start}:{self.y.stop}, x {self.x.start}:{self.x.stop})"


def _edges(sizes):
    return [0, *accumulate(sizes)]


def plan_blocks(y_chunks, x_chunks, max_columns: int) -> list[Block]:
    """Group whole chunks into blocks of at most ``max_columns`` texels (at least one chunk each).

    Whole bands of tile rows are grouped while they fit, so blocks are contiguous ranges of matrix
    columns whenever possible; when one band is too wide, each band is cut into the same groups of tile
    columns, so that the blocks form a grid (needed to reassemble V).

    Parameters
    ----------
    y_chunks, x_chunks : sequence of int
        Chunk sizes along y and x (as in ``dask.array.Array.chunks``).
    max_columns : int
        Largest block, in texels.
    """
    if max_columns < 1:
        raise ValueError(f"max_columns must be positive, got {max_columns}")
    ye, xe = _edges(y_chunks), _edges(x_chunks)
    width = xe[-1]
    blocks: list[Block] = []
    if max(y_chunks) * width <= max_columns:
        start = 0
        while start < len(y_chunks):
            stop = start + 1
            while stop < len(y_chunks) and (ye[stop + 1] - ye[start]) * width <= max_columns:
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
        while stop < len(x_chunks) and (xe[stop + 1] - xe[start]) * tallest <= max_columns:
            stop += 1
        groups.append(slice(xe[start], xe[stop]))
        start = stop
    for i in range(len(y_chunks)):
        for xs in groups:
            blocks.append(Block(len(blocks), slice(ye[i], ye[i + 1]), xs))
    return blocks


def block_grid(blocks: list[Block]) -> list[list[Block]]:
    """Blocks arranged as rows of equal y range (the layout ``dask.array.block`` needs)."""
    rows: dict[tuple[int, int], list[Block]] = {}
    for b in blocks:
        rows.setdefault((b.y.start, b.y.stop), []).append(b)
    return [sorted(row, key=lambda b: b.x.start) for _, row in sorted(rows.items())]
