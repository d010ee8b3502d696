"""Sphinx configuration of btfdist's documentation (``sphinx-build -W -b html docs docs/_build``).

Everything is local: no intersphinx, no notebook execution. The API reference comes from the docstrings
(autodoc + numpydoc), the command-line reference from click (sphinx-click) and the options page from
:data:`btfdist.config.OPTIONS` (the local extension ``_ext/btfdist_docs.py``).
"""

import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE / "_ext"))

import btfdist  # noqa: E402  (the installed package, as users have it)

project = "btfdist"
author = "the btfdist authors"
release = version = btfdist.__version__

extensions = [
    "sphinx.ext.autodoc",
    "numpydoc",
    "sphinx_click",
    "myst_parser",
    "btfdist_docs",
]

source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
root_doc = "index"
exclude_patterns = ["_build", "_ext"]

# autodoc: members in source order; type hints stay in the signature (numpydoc documents the types).
autodoc_member_order = "bysource"
autodoc_typehints = "signature"

# numpydoc renders the sections; tests/test_docstrings.py validates them, so the build does not.
numpydoc_show_class_members = False
numpydoc_class_members_toctree = False
numpydoc_validation_checks = set()

myst_heading_anchors = 3

# "--iters" stays two hyphens (docutils would make an en dash of it).
smartquotes = False

html_theme = "alabaster"
html_title = f"btfdist {release}"
html_static_path = []
html_theme_options = {"page_width": "1200px", "sidebar_width": "240px"}
