"""btfdist: distributed block PCA compression of Bidirectional Texture Functions."""

from ._version import __version__
from .linalg import block_pca

__all__ = ["__version__", "block_pca", "BlockPCA"]


def __getattr__(name):
    # The estimator pulls in scikit-learn: import it only when asked for.
    if name == "BlockPCA":
        from .estimator import BlockPCA

        return BlockPCA
    raise AttributeError(f"module 'btfdist' has no attribute {name!r}")
