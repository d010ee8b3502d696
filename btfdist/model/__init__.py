"""The data model: the raw BTF layout and its matrix view, direction sets, the compressed kinds (pca,
per-channel, localpca) and their decoding, crops. Imports nothing of btfdist but :mod:`btfdist.errors`.

Importing the package registers every compressed kind, so every reader knows them all.
"""

from . import localpca, pca, percolor  # noqa: F401  (each registers its compressed kind)
