"""The compression methods: a registry the front door (:mod:`btfdist.api`) picks from by name.

Like xarray's storage engines (``xarray/backends/plugins.py``), each method is one registered object that
declares its own options, the common options it refuses and how it runs; :func:`btfdist.compress` only
resolves the options, looks the method up and calls it. A method never calls the front door back: the
block factorization every method builds on is :func:`btfdist.pipeline.pca.run_pca`.

Built in: ``pca`` (:mod:`btfdist.methods.pca`), ``localpca`` (:mod:`btfdist.methods.localpca`) and ``per-channel``
(:mod:`btfdist.methods.percolor`).
Another package registers one with :func:`register_method`, or through the entry point group
``btfdist.methods`` (an entry point naming a :class:`Method`), loaded on first lookup.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import dask.config

from ..config import OPTIONS

__all__ = ["METHODS", "Method", "get_method", "register_method", "registered", "unregister_method"]


@dataclass(frozen=True)
class Method:
    """One compression method.

    Parameters
    ----------
    name : str
        What ``method=`` (``--method``) calls it; also the compressed kind it writes, which
        :func:`btfdist.evaluate` dispatches on.
    run : callable
        ``run(inputs, options, client, *, progress) -> xarray.Dataset``: compress the opened
        :class:`~btfdist.pipeline.inputs.Inputs` with the resolved
        :class:`~btfdist.options.CompressOptions` on ``client``; write ``inputs.out`` when it is set.
    summary : callable
        ``summary(ds, out, as_json) -> str``: what ``btfdist compress`` prints for the result.
    evaluate : callable, optional
        ``evaluate(raw, compressed, client, *, block_cols, store, progress, pause_timeout, plots) -> dict``
        for stores of this kind (:func:`btfdist.pipeline.evaluate.evaluate_pca` when None).
    options : type, optional
        A dataclass of the method's own options; its fields are keys of the ``compress`` section of
        :data:`btfdist.config.OPTIONS` (underscores for dashes), and it has ``from_values(values)`` and
        ``for_matrix(m, n, k)``. Given without this method, they are an error.
    option_specs : dict of str to btfdist.config.Option
        Keys the method adds to the ``compress`` section (a method of another package declares its own
        options here; the built-in ones are in the table already). They are then checked, layered and
        defaulted like every other key.
    refuses : dict of str to str
        Common keys (dashed) the method does not combine with, each with the reason (or ""); setting one is
        an error that says why.
    selected_by : str, optional
        A key of its own options that chooses this method when given while ``method`` is "pca" (``color``
        for per-channel).
    needs : str
        How the user asks for it, for the message when its options are given alone.
    description : str
        The method in words, for messages.
    checkpoints : bool
        Whether its runs save checkpoints, so that ``resume`` applies.
    evaluate_plots : bool
        Whether ``evaluate --plots`` applies to its stores (they hold a full factorization's spectrum).
    """

    name: str
    run: Callable
    summary: Callable
    evaluate: Callable | None = None
    options: type | None = None
    option_specs: dict = field(default_factory=dict)
    refuses: dict = field(default_factory=dict)
    selected_by: str | None = None
    needs: str = ""
    description: str = ""
    checkpoints: bool = False
    evaluate_plots: bool = True


#: The registered methods, by name.
METHODS: dict[str, Method] = {}


def register_method(method: Method) -> Method:
    """Make ``method`` known to :func:`btfdist.compress`, the CLI's ``--method`` and :func:`btfdist.evaluate`.

    Parameters
    ----------
    method : Method

    Returns
    -------
    Method
        ``method``.

    Raises
    ------
    ValueError
        If another method of that name is registered.
    """
    if method.name in METHODS and METHODS[method.name] is not method:
        raise ValueError(f"a method named {method.name!r} is registered already")
    section = OPTIONS["compress"]
    for key, spec in method.option_specs.items():
        if key in section and section[key] is not spec:
            raise ValueError(f"method {method.name!r} declares the option {key!r}, which exists already")
    for key, spec in method.option_specs.items():
        section[key] = spec
        dask.config.update_defaults({"btfdist": {"compress": {key: spec.default}}})
    METHODS[method.name] = method
    return method


def unregister_method(name: str) -> None:
    """Forget the method ``name`` and the options it added (a plug-in's teardown; tests use it).

    Parameters
    ----------
    name : str
    """
    method = METHODS.pop(name)
    for key in method.option_specs:
        OPTIONS["compress"].pop(key, None)
        for layer in (dask.config.config, *dask.config.defaults):
            layer.get("btfdist", {}).get("compress", {}).pop(key, None)


_ENTRY_POINTS_LOADED = False


def _load_entry_points() -> None:
    global _ENTRY_POINTS_LOADED
    if _ENTRY_POINTS_LOADED:
        return
    _ENTRY_POINTS_LOADED = True
    from importlib.metadata import entry_points

    for entry in entry_points(group="btfdist.methods"):
        method = entry.load()
        if method.name not in METHODS:
            register_method(method)


def get_method(name: str) -> Method:
    """The registered method ``name``.

    Parameters
    ----------
    name : str

    Returns
    -------
    Method

    Raises
    ------
    ValueError
        An unknown name; the message lists the known ones.
    """
    if name not in METHODS:
        _load_entry_points()
    if name not in METHODS:
        raise ValueError(f"method must be one of {', '.join(sorted(METHODS))}, got {name!r}")
    return METHODS[name]


def registered() -> dict[str, Method]:
    """Every registered method (entry points included), by name.

    Returns
    -------
    dict of str to Method
    """
    _load_entry_points()
    return dict(METHODS)

