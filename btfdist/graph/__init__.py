"""Dask graphs of the block method: pass 1 (block eigenspaces and the merge tree) and pass 2 (projection).

Only wiring lives here: every number is computed by btfdist.linalg.
"""

from .blocks import Block, plan_blocks
from .compress import build_fit, build_projection, build_reads, check_block_finite, rotate_store

__all__ = ["Block", "build_fit", "build_projection", "build_reads", "check_block_finite", "plan_blocks", "rotate_store"]
