"""Every public docstring of btfdist passes numpydoc's validation, as scikit-learn's test_docstrings does.

What is public, found anew on every run (so functions other people add are checked too): every module under
``btfdist`` whose name does not start with ``_``, its ``__all__`` (or, without one, the functions and classes
it defines whose names do not start with ``_``), and the public methods those classes define. The test
names each item, ``btfdist.linalg.project.finish_pca`` say; ``pytest -k finish_pca`` runs one.

The checked rules (numpydoc's codes) are :data:`CHECKED`: a docstring exists and has a summary; every
parameter is documented, with a type, in the signature's order, and nothing else is; a function that
returns something has a Returns section (a generator, Yields); sections are known and in order. Not
checked (as in scikit-learn): See Also, Examples and the extended summary, which not every helper needs.

:data:`NOT_YET` lists the items that do not pass yet, each with the codes it fails. An item on it that
passes now fails the test too, so the list only shrinks: remove the entry when you fix a docstring.
"""

from __future__ import annotations

import importlib
import inspect
import pkgutil

import pytest

numpydoc_validate = pytest.importorskip("numpydoc.validate")

import btfdist  # noqa: E402

CHECKED = {
    "GL06": "unknown section", "GL07": "sections in the wrong order", "GL08": "no docstring",
    "SS01": "no summary", "PR01": "a parameter is not documented", "PR02": "an unknown parameter is documented",
    "PR03": "parameters in the wrong order", "PR04": "a parameter has no type", "PR10": "a colon without spaces",
    "RT01": "no Returns section", "YD01": "no Yields section",
}

# Items that do not pass yet, with the codes they fail (see the module docstring); empty since issue 13.
# Dataclasses and exceptions document their fields (their __init__ parameters) under Parameters, which is
# what numpydoc checks. Add an entry only as a stopgap, with the codes it fails.
NOT_YET: dict[str, set[str]] = {}


def _modules():
    names = ["btfdist"]
    for info in pkgutil.walk_packages(btfdist.__path__, "btfdist."):
        if not any(part.startswith("_") for part in info.name.split(".")):
            names.append(info.name)
    return names


def public_items() -> list[str]:
    """Dotted names of every public function, class and public method of btfdist (see the module docstring)."""
    items = []
    for name in _modules():
        module = importlib.import_module(name)
        exported = getattr(module, "__all__", None)
        if exported is None:
            exported = [n for n in vars(module) if not n.startswith("_")]
        for attr in exported:
            obj = getattr(module, attr, None)
            # Only where it is defined: a re-export (btfdist.compress) is checked in its own module.
            if not (inspect.isfunction(obj) or inspect.isclass(obj)) or obj.__module__ != name:
                continue
            items.append(f"{name}.{attr}")
            if inspect.isclass(obj):
                items.extend(f"{name}.{attr}.{m}" for m, f in vars(obj).items()
                             if not m.startswith("_") and inspect.isfunction(f))
    return items


ITEMS = public_items()


def test_the_walk_finds_the_public_api():
    """The walk is not empty and reaches every layer (a change to it that found nothing would pass)."""
    for expected in ("btfdist.api.compress", "btfdist.linalg.project.finish_pca", "btfdist.io.compressed.open_compressed",
                     "btfdist.io.output.write_store", "btfdist.graph.blocks.auto_block_columns",
                     "btfdist.estimator.BlockPCA.fit"):
        assert expected in ITEMS
    assert len(ITEMS) > 100
    assert not [name for name in ITEMS if "benchlib" in name]   # benchmark scripts live in jobs/, not the package
    stale = sorted(set(NOT_YET) - set(ITEMS))
    assert not stale, f"NOT_YET names items that no longer exist: {stale}"


def _failures(name: str) -> dict[str, str]:
    result = numpydoc_validate.validate(name)
    return {code: message for code, message in result["errors"] if code in CHECKED}


@pytest.mark.parametrize("name", ITEMS)
def test_public_docstring(name):
    failures = _failures(name)
    allowed = NOT_YET.get(name, set())
    new = {code: message for code, message in failures.items() if code not in allowed}
    assert not new, f"{name}: " + "; ".join(f"{code} {message}" for code, message in sorted(new.items()))
    fixed = allowed - set(failures)
    assert not fixed, f"{name} passes {sorted(fixed)} now: remove it from NOT_YET in {__file__}"


def test_the_validator_catches_an_undocumented_parameter():
    """The rules bite: a function with an undocumented parameter and no Returns section fails them."""
    import types

    module = types.ModuleType("btfdist_docstring_probe")

    def probe(a, b=1):
        """Add two numbers.

        Parameters
        ----------
        a : int
            The first.
        """
        return a + b

    probe.__module__ = module.__name__
    module.probe = probe
    import sys

    sys.modules[module.__name__] = module
    try:
        assert {"PR01", "RT01"} <= set(_failures(f"{module.__name__}.probe"))
    finally:
        del sys.modules[module.__name__]


@pytest.mark.parametrize("module", _modules())
def test_examples_hold(module):
    """Every module's ``>>>`` examples run and print what they say (``doctest: +SKIP`` ones excepted)."""
    import doctest

    result = doctest.testmod(importlib.import_module(module), optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE,
                             report=True, verbose=False)
    assert result.failed == 0, f"{result.failed} of {result.attempted} examples of {module} fail (run with -s to see)"
