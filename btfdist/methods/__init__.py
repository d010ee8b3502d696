"""The compression methods: a registry the front door (:mod:`btfdist.api`) picks from by name
(:mod:`btfdist.methods.registry`), and the built-in methods, each registered by its module: ``pca``
(:mod:`.pca`), ``localpca`` (:mod:`.localpca`) and ``per-channel`` (:mod:`.percolor`).
"""

from . import localpca, pca, percolor  # noqa: F401  (each registers its method)
from .registry import METHODS, Method, get_method, register_method, registered, unregister_method

__all__ = ["METHODS", "Method", "get_method", "register_method", "registered", "unregister_method"]
