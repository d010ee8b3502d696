"""The public names of btfdist's data layers, kept importable from ``btfdist.btf`` for earlier callers.

Their homes are :mod:`btfdist.model` (the raw and compressed data models, direction sets, decoding),
:mod:`btfdist.io` (stores, chunk reads, rechunking, DFMF and image files), :mod:`btfdist.synth` (synthetic
BTFs) and :mod:`btfdist.viz` (contact sheets, plots). Every name loads on first use.
"""

import importlib

_HOMES = {
    "btfdist.errors": ("BTFFormatError", "DFMFError", "ImageImportError", "StoreReadError"),
    "btfdist.model.directions": ("DirectionSet", "UBO2003", "UBO2014", "direction_set", "ring_set"),
    "btfdist.model.layout": ("as_matrix", "choose_tile", "columns_to_image", "from_matrix", "make_dataset",
                             "rows_to_directions", "validate_dataset"),
    "btfdist.model.decode": ("decode", "nearest_direction"),
    "btfdist.io.stores": ("open_btf", "write_btf"),
    "btfdist.io.rechunk": ("rechunk_to_columns",),
    "btfdist.io.dfmf": ("export_dfmf", "import_dfmf"),
    "btfdist.io.images": ("import_images", "srgb_to_linear"),
    "btfdist.io.checked": ("checked_variable",),
    "btfdist.synth.materials": ("MATERIALS", "Material", "Mosaic", "surface_maps", "synthesize", "write_synthetic"),
    "btfdist.viz.directions": ("plot_directions",),
    "btfdist.viz.show": ("contact_sheet",),
    "btfdist.viz.decoded": ("write_decoded",),
}
_LAZY = {name: module for module, names in _HOMES.items() for name in names}

__all__ = sorted(_LAZY)


def __getattr__(name):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'btfdist.btf' has no attribute {name!r}")


def __dir__():
    return __all__
