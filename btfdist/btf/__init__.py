"""The BTF data model: layout and validation, direction sets, synthetic BTFs, rechunking, contact sheets,
image-folder import, Bonn DFMF export/import, and decoding parts of a compressed BTF.

The layout and direction sets load eagerly (they need only NumPy, dask and xarray); the synthetic generator
(scikit-image, SciPy), the rechunker (zarr) and the contact sheet (matplotlib) load on first use.
"""

from .directions import UBO2003, UBO2014, DirectionSet, direction_set, plot_directions, ring_set
from .layout import (BTFFormatError, as_matrix, choose_tile, columns_to_image, from_matrix, make_dataset,
                     open_btf, rows_to_directions, validate_dataset, write_btf)

_LAZY = {
    "synthesize": "synth", "write_synthetic": "synth", "surface_maps": "synth", "MATERIALS": "synth",
    "Material": "synth", "Mosaic": "synth",
    "rechunk_to_columns": "rechunk",
    "contact_sheet": "show",
    "export_dfmf": "dfmf", "import_dfmf": "dfmf", "DFMFError": "dfmf",
    "import_images": "images", "ImageImportError": "images", "srgb_to_linear": "images",
    "decode": "decode", "write_decoded": "decode", "nearest_direction": "decode",
    "checked_variable": "reader", "StoreReadError": "reader",
}

__all__ = [
    "BTFFormatError", "DirectionSet", "UBO2003", "UBO2014", "as_matrix", "choose_tile", "columns_to_image",
    "direction_set", "from_matrix", "make_dataset", "open_btf", "plot_directions", "ring_set",
    "rows_to_directions", "validate_dataset", "write_btf", *_LAZY,
]


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module 'btfdist.btf' has no attribute {name!r}")
