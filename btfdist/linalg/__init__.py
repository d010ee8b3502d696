"""Pure math of the block method: arrays in, arrays out (NumPy or CuPy); no dask, no I/O."""

from .block_pca import (DEFAULT_ITERS, DEFAULT_OVERSAMPLE, DEFAULT_TOL, PCAResult, block_pca, check_options,
                        column_blocks, default_keep, leading_basis, reduce_eigenspaces)
from .eigenspace import Eigenspace
from ._validation import SOLVERS
from .empca import block_eigenspace, products, subspace_sine
from .merge import merge, merge_all, tree_reduce
from .metrics import (ErrorTerms, abrdf_rmse, abrdf_rmse_columns, captured_energy, error_terms, largest_principal_angle,
                      reconstruct, relative_frobenius_error)
from .project import Projection, coordinates_in, finish_pca, finish_projection, project, project_and_measure, r_factor, rotate, stack_r

__all__ = [
    "DEFAULT_ITERS", "DEFAULT_OVERSAMPLE", "DEFAULT_TOL", "SOLVERS", "check_options", "coordinates_in",
    "default_keep", "products", "subspace_sine",
    "Eigenspace", "ErrorTerms", "PCAResult", "Projection", "abrdf_rmse", "abrdf_rmse_columns", "block_eigenspace", "block_pca",
    "captured_energy", "column_blocks", "error_terms", "finish_pca", "finish_projection", "largest_principal_angle",
    "leading_basis", "merge", "merge_all", "project", "project_and_measure", "r_factor", "reconstruct", "reduce_eigenspaces",
    "relative_frobenius_error", "rotate", "stack_r", "tree_reduce",
]
