"""btfdist: distributed block PCA compression of Bidirectional Texture Functions."""

from ._version import __version__
from .linalg import block_pca

__all__ = ["__version__", "block_pca", "BlockPCA", "compress", "decode", "evaluate", "open_btf"]


def __getattr__(name):
    # The estimator pulls in scikit-learn: import it only when asked for.
    if name == "BlockPCA":
        from .estimator import BlockPCA

        return BlockPCA
    if name == "open_btf":  # xarray and dask load only when the data model is used
        from .io.stores import open_btf

        return open_btf
    if name in ("compress", "decode", "evaluate"):
        from . import api

        return getattr(api, name)
    raise AttributeError(f"module 'btfdist' has no attribute {name!r}")
