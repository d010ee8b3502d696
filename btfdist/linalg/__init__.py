"""Pure math of the block method: arrays in, arrays out (NumPy or CuPy); no dask, no I/O."""

from .block_pca import PCAResult, block_pca, column_blocks, leading_basis, reduce_eigenspaces
from .eigenspace import Eigenspace
from .empca import block_eigenspace
from .merge import merge, merge_all, tree_reduce
from .metrics import (ErrorTerms, abrdf_rmse, abrdf_rmse_columns, captured_energy, error_terms, largest_principal_angle,
                      reconstruct, relative_frobenius_error)
from .project import Projection, finish_pca, finish_projection, project, project_and_measure, r_factor, rotate, stack_r

__all__ = [
    "Eigenspace", "ErrorTerms", "PCAResult", "Projection", "abrdf_rmse", "abrdf_rmse_columns", "block_eigenspace", "block_pca",
    "captured_energy", "column_blocks", "error_terms", "finish_pca", "finish_projection", "largest_principal_angle",
    "leading_basis", "merge", "merge_all", "project", "project_and_measure", "r_factor", "reconstruct", "reduce_eigenspaces",
    "relative_frobenius_error", "rotate", "stack_r", "tree_reduce",
]
