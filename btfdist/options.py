"""The options of one compress run, resolved once from every layer and checked once.

:func:`resolve_compress` merges the layers of the ``compress`` section of :data:`btfdist.config.OPTIONS`,
lowest first: the package defaults, ``dask.config``, a ``--config`` file, ``BTFDIST_COMPRESS__*``
variables, a preset (:data:`PRESETS`, named by any of those layers or the arguments), then the arguments.
It checks every value against the table and every rule that relates options to each other, and returns a
frozen :class:`CompressOptions`: the common options, the method chosen and that method's own options. The
rules that need the matrix's shape (k at most min(m, n), keep at least k, a method's own bounds) are
:meth:`CompressOptions.for_matrix`, called once the data is opened. No other module checks an option.

Methods (:mod:`btfdist.methods`) declare which options are theirs (their options class, e.g.
:class:`LocalPCAOptions`), which common options they refuse, and which option of theirs selects them; the
rules here read those declarations, so a method registered by a third party is checked the same way.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Mapping

from . import config
from .linalg import defaults as numerics
from .linalg._validation import check_rank

__all__ = ["PRESETS", "ColorOptions", "CompressOptions", "LocalPCAOptions", "Target", "check_target",
           "preset_options", "resolve_compress"]

SECTION = "compress"

# What `btfdist compress --preset` means (chosen from benchmarks/results/tradeoff-cpu.md; docs/knobs.md).
PRESETS: dict[str, dict[str, Any]] = {
    "fast": dict(iters=2, tol=0.0, oversample=20, solver="randomized"),
    # tol 0.0, not None: None would read as "not given" and let a configured tol through.
    "balanced": dict(iters=numerics.ITERS, tol=numerics.TOL or 0.0, oversample=numerics.OVERSAMPLE,
                     solver=numerics.SOLVER),
    "exact": dict(iters=15, tol=1e-3, oversample=30, solver="em"),
}


def preset_options(name: str) -> dict:
    """The options of a preset.

    Parameters
    ----------
    name : {"fast", "balanced", "exact"}
        A key of :data:`PRESETS`.

    Returns
    -------
    dict
        Its options (a copy).

    Raises
    ------
    ValueError
        An unknown name; the message lists the presets.

    Examples
    --------
    >>> preset_options("balanced")["oversample"] == numerics.OVERSAMPLE
    True
    """
    if name not in PRESETS:
        raise ValueError(f"preset must be one of {', '.join(PRESETS)}, got {name!r}")
    return dict(PRESETS[name])


@dataclass(frozen=True)
class Target:
    """What a scene requires of the compression: an ABRDF RMSE at most ``value`` (``kind="abrdf_rmse"``) or
    a captured energy fraction at least ``value`` (``kind="energy"``).

    Parameters
    ----------
    kind : {"abrdf_rmse", "energy"}
        What is measured.
    value : float
        The bound.
    """

    kind: str
    value: float

    def describe(self) -> str:
        """The target in words, for messages.

        Returns
        -------
        str
        """
        return f"ABRDF RMSE <= {self.value:.6g}" if self.kind == "abrdf_rmse" else \
            f"captured energy >= {self.value:.6g}"


def check_target(target_rmse=None, energy=None) -> Target | None:
    """The target from ``compress``'s options (None: a fixed k), checked: a clear error for bad values.

    Parameters
    ----------
    target_rmse : float, optional
        An ABRDF RMSE to reach.
    energy : float, optional
        A captured energy fraction to reach, in (0, 1].

    Returns
    -------
    Target or None

    Examples
    --------
    >>> check_target(energy=0.999)
    Target(kind='energy', value=0.999)
    >>> check_target(target_rmse=0.0)
    Traceback (most recent call last):
    ...
    ValueError: target_rmse must be a positive finite number, got 0.0
    """
    import numbers

    if target_rmse is not None and energy is not None:
        raise ValueError("give target_rmse or energy, not both (CLI: --target-rmse or --energy)")
    if target_rmse is not None:
        if isinstance(target_rmse, bool) or not isinstance(target_rmse, numbers.Real) or \
                not (math.isfinite(target_rmse) and target_rmse > 0):
            raise ValueError(f"target_rmse must be a positive finite number, got {target_rmse!r}")
        return Target("abrdf_rmse", float(target_rmse))
    if energy is not None:
        if isinstance(energy, bool) or not isinstance(energy, numbers.Real) or not 0 < energy <= 1:
            raise ValueError(f"energy must be a fraction in (0, 1], e.g. 0.999; got {energy!r}")
        return Target("energy", float(energy))
    return None


def _field(key: str) -> str:
    return key.replace("-", "_")


def _key(field: str) -> str:
    return field.replace("_", "-")


# --------------------------------------------------------------------------------------------------------
# the methods' own options


@dataclass(frozen=True)
class LocalPCAOptions:
    """The options of the LocalPCA method (:mod:`btfdist.methods.localpca`).

    Parameters
    ----------
    clusters : int
        Clusters C, ``1 <= C <= n`` (texels).
    cluster_k : int
        Components c per cluster: ``1 <= c < k`` and ``C (c + 1) <= n``.
    cluster_iters : int
        Cap on the rounds of k-means and of Mueller's iteration.
    cluster_keep : int or None
        Components each block's per-cluster eigenspace hands to the merges (None: 2c).
    """

    clusters: int
    cluster_k: int
    cluster_iters: int = numerics.CLUSTER_ITERS
    cluster_keep: int | None = None

    @classmethod
    def from_values(cls, values: Mapping) -> LocalPCAOptions:
        """The options from the resolved section (keys spelled with dashes).

        Parameters
        ----------
        values : mapping
            The resolved ``compress`` section.

        Returns
        -------
        LocalPCAOptions

        Raises
        ------
        ValueError
            ``clusters`` or ``cluster-k`` missing.
        """
        if values.get("clusters") is None or values.get("cluster-k") is None:
            raise ValueError("method 'localpca' needs clusters and cluster_k (CLI: --clusters C --cluster-k c)")
        iters = values.get("cluster-iters")
        return cls(int(values["clusters"]), int(values["cluster-k"]),
                   numerics.CLUSTER_ITERS if iters is None else int(iters), values.get("cluster-keep"))

    def for_matrix(self, m: int, n: int, k: int) -> LocalPCAOptions:
        """Checked against the matrix and the full factorization's k, with ``cluster_keep`` filled in.

        Parameters
        ----------
        m, n : int
            Rows and texels of the matrix.
        k : int
            Components of the full factorization.

        Returns
        -------
        LocalPCAOptions

        Raises
        ------
        TypeError, ValueError
            One line naming the option.
        """
        from .linalg.localpca import check_options

        C, c = check_options(self.clusters, self.cluster_k, n, m, coordinates=k)
        keep = 2 * c if self.cluster_keep is None else check_rank(self.cluster_keep, 10**18, 10**18, "cluster_keep")
        if keep < c:
            raise ValueError(f"cluster_keep={keep} must be at least cluster_k={c}")
        return dataclasses.replace(self, clusters=C, cluster_k=c, cluster_keep=keep)


@dataclass(frozen=True)
class ColorOptions:
    """The options of the per-channel method (:mod:`btfdist.methods.percolor`).

    Parameters
    ----------
    color : {"ycocg", "ycbcr"}
        The colour decorrelation.
    chroma_k : int or None
        Components per chroma channel (None: ``ceil(k / 4)``).
    """

    color: str
    chroma_k: int | None = None

    @classmethod
    def from_values(cls, values: Mapping) -> ColorOptions:
        """The options from the resolved section (keys spelled with dashes).

        Parameters
        ----------
        values : mapping
            The resolved ``compress`` section.

        Returns
        -------
        ColorOptions
        """
        if values.get("color") is None:
            raise ValueError("method 'per-channel' needs color (CLI: --color ycocg or --color ycbcr)")
        return cls(values["color"], values.get("chroma-k"))

    def for_matrix(self, m: int, n: int, k: int) -> ColorOptions:
        """With ``chroma_k`` filled in (``ceil(k / 4)``, at least 1) and checked.

        Parameters
        ----------
        m, n : int
            Rows and texels of the matrix.
        k : int
            Components of the luma channel.

        Returns
        -------
        ColorOptions
        """
        chroma_k = max(1, math.ceil(k / 4)) if self.chroma_k is None else check_rank(self.chroma_k, m, n, "chroma_k")
        return dataclasses.replace(self, chroma_k=chroma_k)


# --------------------------------------------------------------------------------------------------------
# the common options


@dataclass(frozen=True)
class CompressOptions:
    """Every option of one compress run, resolved and checked (:func:`resolve_compress`).

    The fields are the keys of the ``compress`` section of :data:`btfdist.config.OPTIONS` (dashes as
    underscores; their meaning is the table's help text), except the method's own keys, which live in
    ``method_options``, and ``target_rmse`` / ``energy``, which become ``target``.

    Parameters
    ----------
    method : str
        The method's name (:mod:`btfdist.methods`).
    method_options : object or None
        The method's own options (:class:`LocalPCAOptions`, :class:`ColorOptions`, ...).
    target : Target or None
        The rank by error target, or None for a fixed k.
    k, iters, tol, oversample, solver, v, keep, split_every, merge, seed, block_cols, dtype, backend : optional
        As in :data:`btfdist.config.OPTIONS`.
    tf32, keep_blocks, reader, texels, views, lights, overwrite, checkpoint, resume, preset : optional
        As in :data:`btfdist.config.OPTIONS`. ``keep`` is None until :meth:`for_matrix` fills it in;
        ``checkpoint`` is False where the run saves none (V in one pass, the sequential merge order).
    """

    method: str
    method_options: Any
    target: Target | None
    k: int
    iters: int
    tol: float | None
    oversample: int
    solver: str
    v: str
    keep: int | None
    split_every: int
    merge: str
    seed: int
    block_cols: int | None
    dtype: str
    backend: str | None
    tf32: bool
    keep_blocks: str
    reader: str
    texels: Any
    views: Any
    lights: Any
    overwrite: bool
    checkpoint: bool
    resume: bool
    preset: str | None

    def replace(self, **changes) -> CompressOptions:
        """A copy with some fields changed (:func:`dataclasses.replace`).

        Parameters
        ----------
        **changes
            Fields and their new values.

        Returns
        -------
        CompressOptions
        """
        return dataclasses.replace(self, **changes)

    def for_matrix(self, m: int, n: int) -> CompressOptions:
        """Checked against an m x n matrix: ``k <= min(m, n)``, ``keep`` filled in and at least ``k``, and
        the method's own options checked (their ``for_matrix``).

        Parameters
        ----------
        m, n : int
            Rows and columns of the matrix.

        Returns
        -------
        CompressOptions

        Raises
        ------
        ValueError
            One line naming the option.
        """
        k = check_rank(self.k, m, n)
        keep = max(2 * k, k + self.oversample) if self.keep is None else self.keep
        if keep < k:
            raise ValueError(f"keep={keep} must be at least k={k}")
        own = self.method_options
        if own is not None and hasattr(own, "for_matrix"):
            own = own.for_matrix(m, n, k)
        return self.replace(k=k, keep=keep, method_options=own)

    def parameters(self) -> dict:
        """The numerical options as an output's attrs record them (``parameters``).

        Returns
        -------
        dict
        """
        return dict(k=self.k, target_rmse=self.target.value if self.target and self.target.kind == "abrdf_rmse"
                    else None, energy=self.target.value if self.target and self.target.kind == "energy" else None,
                    iters=self.iters, keep=self.keep, split_every=self.split_every, seed=self.seed,
                    dtype=self.dtype, tf32=self.tf32, tol=self.tol, oversample=self.oversample,
                    solver=self.solver, v=self.v, merge=self.merge, preset=self.preset, keep_blocks=self.keep_blocks)


def _common_fields() -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(CompressOptions) if f.name not in ("method", "method_options",
                                                                                        "target"))


def resolve_compress(arguments: Mapping | None = None, *, config_file=None, methods: Mapping,
                     has_output: bool = True) -> CompressOptions:
    """Resolve the ``compress`` options of one run from every layer and check every rule between them.

    Parameters
    ----------
    arguments : mapping, optional
        Options given explicitly (keys with ``_`` or ``-``); None values are "not given".
    config_file : path, optional
        A YAML config file (:func:`btfdist.config.load_file`).
    methods : mapping of str to Method
        The registered methods (:data:`btfdist.methods.METHODS`): each declares ``options`` (its options
        class or None), ``refuses`` (common keys it does not take), ``selected_by`` (a key of its own that
        chooses it when given) and ``checkpoints`` (whether it can resume).
    has_output : bool, default True
        Whether the run writes an output (``resume`` needs one).

    Returns
    -------
    CompressOptions

    Raises
    ------
    ConfigError
        An unknown key, a value of the wrong type or out of range, in whichever layer it is.
    ValueError
        Options that do not go together (the message names them), an unknown method or preset.
    """
    given = {key: value for key, value in (arguments or {}).items() if value is not None}
    given = config.validate({SECTION: given}, "arguments").get(SECTION, {}) if given else {}
    layered = config.resolve(SECTION, config_file=config_file)
    preset = given.get("preset", layered["preset"])
    values = {**layered, **(preset_options(preset) if preset is not None else {}), **given, "preset": preset}
    values = config.validate({SECTION: values}, "configuration")[SECTION]
    method = _choose_method(values, given, methods)
    _check_ownership(values, method, methods)
    own = method.options.from_values(values) if method.options is not None else None
    target = check_target(values["target-rmse"], values["energy"])
    if target is not None and values["v"] == "one-pass":
        where = "" if given.get("v") == "one-pass" else " (v is 'one-pass' in the configuration)"
        raise ValueError(f"a rank chosen by --target-rmse/--energy is verified in pass 2; V in one pass has "
                         f"none{where}; use v='projection'")
    checkpoint, resume = values["checkpoint"], values["resume"]
    if resume and not getattr(method, "checkpoints", False):
        raise ValueError(f"resume is not an option of {method.description or method.name} (it keeps no "
                         "checkpoints)")
    if values["v"] != "projection" or values["merge"] != "tree":
        if resume:
            raise ValueError("resume needs V by projection and the tree merge order (only they save checkpoints)")
        checkpoint = False
    if resume and (not has_output or not checkpoint):
        raise ValueError("resume needs an output and checkpoints on (it continues the checkpoint beside the output)")
    common = {name: values[_key(name)] for name in _common_fields()}
    common.update(checkpoint=bool(checkpoint and has_output and getattr(method, "checkpoints", False)),
                  resume=resume)
    return CompressOptions(method=method.name, method_options=own, target=target, **common)


def _choose_method(values: dict, given: dict, methods: Mapping):
    """The method named by ``method``, or the one whose selecting option is set while ``method`` is "pca"."""
    name = values["method"]
    if name not in methods:
        raise ValueError(f"method must be one of {', '.join(sorted(methods))}, got {name!r}")
    if name == "pca":
        for method in methods.values():
            if method.selected_by is not None and values.get(method.selected_by) is not None:
                return method
    return methods[name]


def _check_ownership(values: dict, method, methods: Mapping) -> None:
    """Options of another method, or common options the chosen method refuses, are errors."""
    mine = set(_own_keys(method))
    for other in methods.values():
        if other is method:
            continue
        stray = [key for key in _own_keys(other)   # set to something other than its default, in any layer
                 if key not in mine and values.get(key) != config.OPTIONS[SECTION][key].default]
        if stray:
            names = [_field(key) for key in stray]
            listed = names[0] if len(names) == 1 else ", ".join(names[:-1]) + " and " + names[-1]
            raise ValueError(f"{listed} need{'s' if len(names) == 1 else ''} {other.needs or repr(other.name)}")
    refused = [key for key in method.refuses if values.get(key) not in (None, False)]
    if refused:
        reasons = sorted({method.refuses[key] for key in refused if method.refuses[key]})
        raise ValueError(f"method {method.name!r} does not take {', '.join(_field(k) for k in refused)}"
                         + "".join(f": {reason}" for reason in reasons))


def _own_keys(method) -> tuple[str, ...]:
    if method.options is None:
        return ()
    return tuple(_key(f.name) for f in dataclasses.fields(method.options))
