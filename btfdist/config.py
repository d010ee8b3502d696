"""btfdist's options: the one table of every key (:data:`OPTIONS`), and its layers through dask.config.

:data:`OPTIONS` declares, for each key of each section (``compress``, ``cluster``, ``job``), its type, range,
choices, default and help text. Everything else derives from it: the package defaults registered with
``dask.config.update_defaults`` at import (``dask.config.get("btfdist.compress.k")``), the checks of every
layer (:func:`validate`), the command-line options (:mod:`btfdist.cli.options`), the keyword arguments of
:func:`btfdist.compress` and the constraints of :class:`btfdist.BlockPCA`. The numerical defaults come from
:mod:`btfdist.linalg.defaults`, where the method's kernels take theirs.

Values are read at call time, so ``dask.config.set`` and files loaded later take effect. Environment
variables ``BTFDIST_<SECTION>__<KEY>`` are collected by ``donfig.config_obj.collect_env`` (the library behind
``dask.config``, already a dependency of zarr), at call time, and then checked against :data:`OPTIONS` like
every other layer, so a misspelt key is an error, not an ignored option. One step stays here: collect_env
types values with ``ast.literal_eval`` whatever the key (``yes`` stays a string, ``1`` becomes an int even
for a boolean key), so :func:`env_options` re-reads each value by its key's type: ``yes/no/true/false/1/0``
are booleans only for boolean keys, ``null``/``none`` is None only where allowed.
"""

from __future__ import annotations

import math
import numbers
import os
import reprlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import dask.config
import yaml

from .errors import ConfigError
from .linalg import defaults as numerics
from .linalg._validation import ITERS_REASON

#: The colour models of ``compress.color``: the keys of :data:`btfdist.model.percolor.COLOR_MODELS` (a test
#: keeps them equal), spelled here so that the options table, and with it every command's ``--help``,
#: loads without the data model (xarray, dask.array).
COLOR_MODEL_NAMES = ("ycocg", "ycbcr")

ENV_PREFIX = "BTFDIST_"


def _memory_limit(value) -> str | None:
    """None if ``value`` is a memory limit distributed accepts ("auto", "4GiB", a byte count), else why not."""
    from dask.utils import parse_bytes

    if value == "auto":
        return None
    try:
        nbytes = parse_bytes(value)
    except (ValueError, TypeError):
        return "a size like 4GiB or 500MB, a number of bytes, or auto"
    return None if nbytes > 0 else "a positive size"


@dataclass(frozen=True)
class Option:
    """What one key accepts, its default and what it does.

    Parameters
    ----------
    kind : {int, float, bool, str, dict, "size", "selection"}
        The value's type; ``float`` also takes an integer, ``"size"`` a memory size (str or int bytes),
        ``"selection"`` indices of an axis (a text like ``"0:10,20"``, a slice, an int or a list of ints;
        checked against the axis when the data is opened).
    nullable : bool
        Whether ``null`` (None) is allowed.
    minimum : number, optional
        Smallest allowed value (excluded when ``exclusive``).
    exclusive : bool
        Whether ``minimum`` itself is excluded.
    maximum : number, optional
        Largest allowed value (excluded when ``maximum_exclusive``).
    maximum_exclusive : bool
        Whether ``maximum`` itself is excluded.
    choices : tuple of str
        The allowed strings, when there are only a few.
    why : str
        Said after a range error: why the bound is there.
    check : callable, optional
        Further check of a value of the right kind: returns None when it is fine, else what the value must
        be (for the message).
    default : object
        The package default (what ``dask.config.get`` returns when no layer sets the key).
    help : str
        One sentence for ``--help``, the docs and docstrings.
    """

    kind: Any
    nullable: bool = False
    minimum: float | None = None
    exclusive: bool = False
    maximum: float | None = None
    maximum_exclusive: bool = False
    choices: tuple = ()
    why: str = ""
    check: Callable[[Any], str | None] | None = None
    default: Any = None
    help: str = ""

    def describe(self) -> str:
        """The accepted values in words, for messages (``"int or null"``).

        Returns
        -------
        str
            The kind's name (``"a size like 4GiB or auto"`` for sizes, ``"a mapping"`` for dicts), with
            ``" or null"`` when nullable.
        """
        if self.kind == "size":
            names = ["a size like 4GiB", "auto"]
        elif self.kind is dict:
            names = ["a mapping"]
        elif self.kind == "selection":
            names = ["indices like 0:10,20"]
        else:
            names = [self.kind.__name__]
        return " or ".join(names + (["null"] if self.nullable else []))


_SEED_WHY = "seeds of NumPy's SeedSequence are non-negative"

# The one table of what every key accepts (keys spelled with dashes).
OPTIONS: dict[str, dict[str, Option]] = {
    "compress": {
        "k": Option(int, minimum=1, default=120, help="Number of components."),
        "method": Option(str, default="pca",
                         help="pca: one factorization of all texels; localpca: after it, clusters of texels with "
                              "cluster-k components each (Mueller et al. 2003); per-channel: chosen by color."),
        "preset": Option(str, nullable=True,
                         help="Knob settings from the trade-off sweep (fast, balanced, exact); options given "
                              "explicitly win over them, they win over the config and the environment."),
        "iters": Option(int, minimum=1, why=ITERS_REASON, default=numerics.ITERS,
                        help="Subspace iterations per block, the cap when tol is given; at least 1 (0 would keep "
                             "each block's random start)."),
        "tol": Option(float, nullable=True, minimum=0, maximum=1, maximum_exclusive=True, default=numerics.TOL,
                      why="it is the sine of a principal angle",
                      help="Stop a block's iterations once its leading-k subspace moves less than this (sine of "
                           "the largest principal angle between iterates); null: every iteration (also 0)."),
        "oversample": Option(int, minimum=0, default=numerics.OVERSAMPLE,
                             help="Extra columns per block; blocks hand k + oversample components to the merges."),
        "solver": Option(str, choices=numerics.SOLVERS, default=numerics.SOLVER,
                         help="Per-block solver: em (the seed's), randomized (Halko, QR-normalized power "
                              "iterations), exact (dense SVD, small blocks)."),
        "v": Option(str, choices=numerics.V_MODES, default=numerics.V,
                    help="V by a second pass projecting the data on U, or in one pass from each block's kept "
                         "coordinates (half the reads; error report estimated)."),
        "keep": Option(int, nullable=True, minimum=1,
                       help="Components kept by each merge; null: max(2k, k + oversample)."),
        "split-every": Option(int, minimum=2, default=numerics.SPLIT_EVERY, help="Children per merge node."),
        "merge": Option(str, choices=numerics.MERGE_ORDERS, default=numerics.MERGE,
                        help="Merge order: a tree (split-every children a node) or the seed's sequential chain."),
        "seed": Option(int, minimum=0, why=_SEED_WHY, default=numerics.SEED,
                       help="Seed of the EM-PCA starts (each block's is drawn from it and the block index)."),
        "block-cols": Option(int, nullable=True, minimum=1,
                             help="Texels per block, rounded to whole chunks; null: from the workers' memory."),
        "dtype": Option(str, choices=numerics.COMPUTE_DTYPES, default=numerics.DTYPE,
                        help="Dtype of the large products."),
        "backend": Option(str, nullable=True, choices=("numpy", "cupy"),
                          help="Array library of the blocks; null: CuPy on GPU workers, else NumPy."),
        "tf32": Option(bool, default=False,
                       help="GPU: float32 products on TF32 tensor cores (faster; error measured in the README)."),
        "keep-blocks": Option(str, choices=("auto", "always", "never"), default="auto",
                              help="Keep the blocks in the workers' memory (GPU memory on GPU workers) between "
                                   "pass 1 and pass 2, so the store is read once: auto when the blocks and the "
                                   "tasks' working copies fit 70 % of a GPU's memory (a host worker's spill "
                                   "threshold), always, or never (read twice)."),
        "reader": Option(str, choices=("auto", "zarr"), default="auto",
                         help="auto: read chunk files directly (threads; pinned memory and nvCOMP on GPUs) where "
                              "the store's layout allows; zarr: through zarr-python."),
        "target-rmse": Option(float, nullable=True, minimum=0, exclusive=True, why="an ABRDF RMSE to reach is positive",
                              help="Deliver the smallest rank <= k whose ABRDF RMSE is at most this (estimated in "
                                   "pass 1, verified in pass 2; a warning if it is not met)."),
        "energy": Option(float, nullable=True, minimum=0, exclusive=True, maximum=1, why="a fraction in (0, 1], e.g. 0.999",
                         help="Deliver the smallest rank <= k that captures this fraction (e.g. 0.999) of the "
                              "centred energy."),
        "texels": Option("selection", nullable=True,
                         help="Compress only this texel rectangle Y0:Y1,X0:X1 (reads only the chunks that "
                              "overlap it)."),
        "views": Option("selection", nullable=True,
                        help="Only these views, e.g. 0:10,20 (every chunk holds all directions: saves compute, "
                             "not reads)."),
        "lights": Option("selection", nullable=True, help="Only these lights, e.g. 0:40."),
        "color": Option(str, nullable=True, choices=COLOR_MODEL_NAMES,
                        help="Decorrelate the colour first (the per-channel method); luma gets k components, "
                             "each chroma channel chroma-k."),
        "chroma-k": Option(int, nullable=True, minimum=1,
                           help="With color: components per chroma channel; null: ceil(k / 4)."),
        "clusters": Option(int, nullable=True, minimum=1, help="LocalPCA: number of clusters C."),
        "cluster-k": Option(int, nullable=True, minimum=1, help="LocalPCA: components per cluster c (less than k)."),
        "cluster-iters": Option(int, nullable=True, minimum=1, why=ITERS_REASON,
                                help=f"LocalPCA: cap on the rounds of k-means and of the local-PCA iteration; "
                                     f"null: {numerics.CLUSTER_ITERS}."),
        "cluster-keep": Option(int, nullable=True, minimum=1,
                               help="LocalPCA: components each block's cluster eigenspace hands to the merges; "
                                    "null: 2 cluster-k."),
        "overwrite": Option(bool, default=False, help="Replace an existing output that btfdist wrote."),
        "checkpoint": Option(bool, default=True,
                             help="Save finished blocks and merges beside the output (.OUT.checkpoint/) for resume."),
        "resume": Option(bool, default=False,
                         help="Continue an interrupted run from its checkpoint beside the output: finished "
                              "blocks are not recomputed."),
    },
    "cluster": {
        "workers": Option(int, nullable=True, minimum=1,
                          help="LocalCluster worker processes; null: sized to the machine."),
        "threads-per-worker": Option(int, nullable=True, minimum=1, help="Threads per LocalCluster worker."),
        "memory-limit": Option("size", nullable=True, check=_memory_limit, default="auto",
                               help="Memory limit per LocalCluster worker, e.g. 4GiB; auto: the machine's memory "
                                    "over the workers."),
        "scheduler": Option(str, nullable=True,
                            help="Address of a running scheduler to use, e.g. tcp://10.0.0.5:8786."),
        "scheduler-file": Option(str, nullable=True, help="Scheduler file of a running scheduler to use."),
        "gpu": Option(bool, default=False,
                      help="LocalCUDACluster: one worker per GPU, CuPy blocks (needs btfdist[gpu])."),
        "gpu-memory-limit": Option("size", nullable=True, check=_memory_limit,
                                   help="GPU workers: cap each worker's CuPy memory pool at this size (blocks are "
                                        "planned for it, and nothing allocates past it), e.g. 8GiB; null: the "
                                        "card's memory."),
        "gpu-warmup": Option(bool, default=True,
                             help="GPU workers: at start, compile the CuPy kernels the block tasks use (in "
                                  "parallel, into CuPy's kernel cache) and create the CUDA context and library "
                                  "handles, while the input is opened."),
        "timeout": Option(float, minimum=0, exclusive=True, default=10.0,
                          help="Seconds to wait for a scheduler before failing."),
        "local-workers": Option(str, choices=("auto", "threads", "processes"), default="auto",
                                help="A LocalCluster of one in-process worker with a thread per core, or of worker "
                                     "processes; auto: threads for data up to 1 GiB per core and a quarter of the "
                                     "memory, else processes."),
        "progress": Option(bool, default=True, help="Text progress bars on stderr."),
        "host": Option(str, default="127.0.0.1",
                       help="Interface a LocalCluster's scheduler and workers listen on; 0.0.0.0: every "
                            "interface."),
        "dashboard": Option(str, choices=("auto", "on", "off"), default="auto",
                            help="Serve the Dask dashboard of a cluster btfdist starts; auto: on, except for a "
                                 "local cluster of in-process threads reading at most 1 GiB (a run of seconds, "
                                 "which the dashboard's start would slow by about a second)."),
        "dashboard-address": Option(str, nullable=True,
                                    help="host:port of the dashboard of a cluster btfdist starts; null: a free port on 127.0.0.1 (whatever host is)."),
        "pause-timeout": Option(float, minimum=0, exclusive=True, default=300.0,
                                help="Seconds every worker may stay paused (out of memory) before the run fails."),
        "jobqueue": Option(dict, nullable=True,
                           help="Batch-system workers through dask-jobqueue: a mapping (system: slurm or pbs, "
                                "jobs, gpus-per-job, ...; deploy/README.md)."),
        "private": Option(bool, default=True,
                          help="A cluster of local worker processes btfdist starts speaks TLS with a throw-away "
                               "certificate made for the run, whose key only its processes hold: no other user "
                               "of the machine can connect to its scheduler or workers (in-process workers are "
                               "private anyway); false: plain TCP. Needs the cryptography package."),
        "tls-ca-file": Option(str, nullable=True,
                              help="TLS: CA certificate (PEM) that signed the scheduler's and workers' certificates."),
        "tls-cert": Option(str, nullable=True, help="TLS: this client's certificate (PEM)."),
        "tls-key": Option(str, nullable=True, help="TLS: this client's private key (PEM)."),
    },
    # What a job (jobs/compress.py, `btfdist compress --config FILE`) compresses.
    "job": {
        "input": Option(str, nullable=True,
                        help="Raw BTF store a job compresses (`btfdist compress --config FILE` without RAW)."),
        "output": Option(str, nullable=True, help="Compressed store it writes."),
    },
}

#: The package defaults, ``{"btfdist": {section: {key: default}}}``, as dask.config holds them.
DEFAULTS: dict = {"btfdist": {section: {key: option.default for key, option in keys.items()}
                              for section, keys in OPTIONS.items()}}
dask.config.update_defaults(DEFAULTS)


def default(section: str, key: str):
    """The package default of one key.

    Parameters
    ----------
    section, key : str
        As in :data:`OPTIONS` (key spelled with dashes or underscores).

    Returns
    -------
    object

    Examples
    --------
    >>> default("compress", "split_every")
    2
    """
    return OPTIONS[section][key.replace("_", "-")].default


#: At most this many characters of a bad value go into its error message.
_SHOWN_CHARS = 80
_SHORT = reprlib.Repr()
_SHORT.maxlevel, _SHORT.maxtuple, _SHORT.maxlist, _SHORT.maxdict, _SHORT.maxset = 2, 4, 4, 4, 4
_SHORT.maxstring = _SHORT.maxother = _SHORT.maxlong = _SHOWN_CHARS


def _shown(value) -> str:
    """``repr(value)`` cut to about :data:`_SHOWN_CHARS` characters, without building the whole repr (a
    nested value of a YAML alias bomb has an exponentially long one).

    Examples
    --------
    >>> _shown([[1, 2, 3, 4, 5]] * 3)
    '[[1, 2, 3, 4, ...], [1, 2, 3, 4, ...], [1, 2, 3, 4, ...]]'
    >>> len(_shown("x" * 10_000)) <= _SHOWN_CHARS
    True
    """
    text = _SHORT.repr(value)
    return text if len(text) <= _SHOWN_CHARS else text[:_SHOWN_CHARS - 3] + "..."


def _check_value(option: Option, value, where: str):
    """``value`` normalized (Python int/float), or ConfigError naming ``where``."""
    if value is None:
        if option.nullable:
            return None
        raise ConfigError(f"{where} must be {option.describe()}, got null")
    kind = option.kind
    if kind is bool:
        ok = isinstance(value, bool)
    elif kind is int:
        ok = isinstance(value, numbers.Integral) and not isinstance(value, bool)
        value = int(value) if ok else value
    elif kind is float:
        ok = isinstance(value, numbers.Real) and not isinstance(value, bool)
        value = float(value) if ok else value
        if ok and not math.isfinite(value):
            raise ConfigError(f"{where} must be a finite number, got {_shown(value)}")
    elif kind is dict:
        ok = isinstance(value, dict)
    elif kind == "selection":
        ok = isinstance(value, (str, slice, list, tuple, numbers.Integral)) and not isinstance(value, bool)
    elif kind == "size":
        ok = (isinstance(value, str) or isinstance(value, numbers.Integral)) and not isinstance(value, bool)
        value = int(value) if ok and not isinstance(value, str) else value
    else:
        ok = isinstance(value, str)
    if not ok:
        raise ConfigError(f"{where} must be {option.describe()}, got {_shown(value)}")
    if option.choices and value not in option.choices:
        raise ConfigError(f"{where} must be one of {', '.join(option.choices)}, got {_shown(value)}")
    why = f" ({option.why})" if option.why else ""
    if option.minimum is not None and (value <= option.minimum if option.exclusive else value < option.minimum):
        bound = f"greater than {option.minimum:g}" if option.exclusive else f"at least {option.minimum:g}"
        raise ConfigError(f"{where} must be {bound}, got {_shown(value)}{why}")
    if option.maximum is not None and (value >= option.maximum if option.maximum_exclusive else value > option.maximum):
        bound = f"below {option.maximum:g}" if option.maximum_exclusive else f"at most {option.maximum:g}"
        raise ConfigError(f"{where} must be {bound}, got {_shown(value)}{why}")
    if option.check is not None:
        problem = option.check(value)
        if problem:
            raise ConfigError(f"{where} must be {problem}, got {_shown(value)}")
    return value


def validate(options: dict, source: str) -> dict:
    """Check a ``{section: {key: value}}`` mapping against :data:`OPTIONS`; return it normalized.

    Keys may use ``-`` or ``_``. Raises :class:`ConfigError` naming the source, the key and the fix.

    Parameters
    ----------
    options : dict
        Sections (``compress``, ``cluster``, ``job``) of key/value pairs, keys as in :data:`OPTIONS`.
    source : str
        Where the options came from (a file name, ``environment``, ``arguments``), for the messages.

    Returns
    -------
    dict
        The same sections with keys spelled with ``-`` and values of the declared type.

    Examples
    --------
    >>> validate({"compress": {"block_cols": 512}}, "example")
    {'compress': {'block-cols': 512}}
    >>> validate({"cluster": {"workers": 0}}, "example")
    Traceback (most recent call last):
    ...
    btfdist.errors.ConfigError: example: cluster.workers must be at least 1, got 0
    """
    if not isinstance(options, dict):
        raise ConfigError(f"{source}: expected a mapping of sections (compress, cluster, job), got {type(options).__name__}")
    out: dict = {}
    for section, values in options.items():
        if section not in OPTIONS:
            raise ConfigError(f"{source}: unknown section {section!r}; known: {', '.join(OPTIONS)}")
        if not isinstance(values, dict):
            raise ConfigError(f"{source}: section {section!r} must be a mapping")
        for raw_key, value in values.items():
            key = str(raw_key).replace("_", "-")
            if key not in OPTIONS[section]:
                raise ConfigError(f"{source}: unknown key {section}.{raw_key}; known: {', '.join(OPTIONS[section])}")
            out.setdefault(section, {})[key] = _check_value(OPTIONS[section][key], value,
                                                            f"{source}: {section}.{raw_key}")
    return out


#: The most bytes a config file may have, and the most values (scalars, list items, mapping entries) it may
#: hold once YAML's aliases are expanded: a few hundred options need a few KiB; a "billion laughs" file of
#: nested aliases is small on disk, small once loaded (its lists are shared), but exponential to walk or print.
MAX_CONFIG_BYTES = 2**20
MAX_CONFIG_VALUES = 100_000


def _exceeds(data, limit: int) -> bool:
    """Whether ``data`` (as YAML loaded it) holds more than ``limit`` values, counting a shared (aliased) list
    or mapping once per place it appears; stops counting at ``limit``.

    Examples
    --------
    >>> ten = list(range(10))
    >>> _exceeds([ten] * 10, 200), _exceeds([[ten] * 10] * 10, 200)
    (False, True)
    """
    count, stack = 0, [data]
    while stack:
        item = stack.pop()
        count += 1
        if count > limit:
            return True
        if isinstance(item, dict):
            stack.extend(item.keys())
            stack.extend(item.values())
        elif isinstance(item, (list, tuple)):
            stack.extend(item)
    return False


def load_file(path) -> dict:
    """Read and validate a YAML config file (with or without the top-level ``btfdist:`` key).

    Parameters
    ----------
    path : str or path-like
        The file.

    Returns
    -------
    dict
        Its sections, normalized by :func:`validate` (empty for an empty file).

    Raises
    ------
    ConfigError
        If the file does not exist, is not valid YAML or holds an invalid option.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist")
    size = path.stat().st_size
    if size > MAX_CONFIG_BYTES:
        raise ConfigError(f"config file {path} is {size} bytes, more than a config file needs ({MAX_CONFIG_BYTES}): "
                          "is it the right file?")
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"config file {path} is not valid YAML: {str(exc).splitlines()[0]}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"config file {path} is not UTF-8 text (byte {exc.start}: {exc.reason})") from None
    if _exceeds(data, MAX_CONFIG_VALUES):
        raise ConfigError(f"config file {path} holds more than {MAX_CONFIG_VALUES} values once its YAML aliases are "
                          "expanded (an alias bomb?): write the values out")
    if isinstance(data, dict) and set(data) == {"btfdist"}:
        data = data["btfdist"]
    return validate(data, str(path))


_TRUE, _FALSE, _NULL = ("1", "true", "yes"), ("0", "false", "no"), ("", "null", "none")


def _parse_env(option: Option, raw: str, where: str):
    """The typed value of an environment variable's text, by its key's declared type."""
    text = raw.strip()
    if option.nullable and text.lower() in _NULL:
        return None
    if option.kind is bool:
        if text.lower() in _TRUE:
            return True
        if text.lower() in _FALSE:
            return False
        raise ConfigError(f"{where} must be a boolean (true/false, yes/no, 1/0), got {raw!r}")
    if option.kind in (int, float):
        try:
            return option.kind(text)
        except ValueError:
            raise ConfigError(f"{where} must be {option.describe()}, got {raw!r}") from None
    if option.kind == "size" and text.isdigit():
        return int(text)
    return raw


def env_options(environ=None) -> dict:
    """Options from ``BTFDIST_<SECTION>__<KEY>=value`` variables, each parsed by its key's type and checked.

    Parameters
    ----------
    environ : mapping of str to str, optional
        The environment (default ``os.environ``, read at each call).

    Returns
    -------
    dict
        ``{section: {key: value}}`` with keys spelled with ``-``.

    Raises
    ------
    ConfigError
        Naming the variable: an unknown section or key, a name without ``__``, or a value its key refuses.

    Examples
    --------
    >>> env_options({"BTFDIST_COMPRESS__OVERWRITE": "yes", "BTFDIST_CLUSTER__SCHEDULER": "no"})
    {'compress': {'overwrite': True}, 'cluster': {'scheduler': 'no'}}
    """
    from donfig.config_obj import collect_env

    environ = os.environ if environ is None else environ
    ours = {name: value for name, value in environ.items() if name.startswith(ENV_PREFIX)}
    found: dict = {}
    for section, values in collect_env(ENV_PREFIX, ours).items():
        if not isinstance(values, dict) or any(isinstance(v, dict) for v in values.values()):
            names = ", ".join(sorted(n for n in ours if n[len(ENV_PREFIX):].lower().startswith(section)))
            raise ConfigError(f"environment variable {names}: expected {ENV_PREFIX}<SECTION>__<KEY>")
        for raw_key, value in values.items():
            name = f"{ENV_PREFIX}{section.upper()}__{raw_key.upper()}"
            where = f"environment variable {name}"
            key = raw_key.replace("_", "-")
            if section not in OPTIONS or key not in OPTIONS[section]:
                validate({section: {raw_key: None}}, where)   # raises, naming the unknown section or key
            text = ours.get(name, value if isinstance(value, str) else repr(value))
            value = _parse_env(OPTIONS[section][key], text, f"{where}: {section}.{raw_key}")
            found.setdefault(section, {}).update(validate({section: {raw_key: value}}, where)[section])
    return found


def resolve(section: str, overrides: dict | None = None, config_file=None) -> dict[str, Any]:
    """Options of one section: defaults < dask.config < config file < environment < explicit overrides.

    Every layer is checked against :data:`OPTIONS`, the merged result too (a value set through
    ``dask.config.set`` included).

    Parameters
    ----------
    section : str
        The section, e.g. ``"compress"``, ``"cluster"`` or ``"job"``.
    overrides : dict, optional
        Explicit values (keys with ``_`` or ``-``); entries that are None are ignored (an unset CLI option).
    config_file : str or path-like, optional
        A YAML config file (:func:`load_file`).

    Returns
    -------
    dict
        Every key of the section, spelled with ``-``, with its resolved value.

    Raises
    ------
    ConfigError
        If a layer or the merged result holds an invalid option.
    """
    options = dict(dask.config.get(f"btfdist.{section}"))
    layers = []
    if config_file is not None:
        layers.append(load_file(config_file))
    layers.append(env_options())
    for layer in layers:
        options.update(layer.get(section, {}))
    given = {k.replace("_", "-"): v for k, v in (overrides or {}).items() if v is not None}
    options.update(validate({section: given}, "arguments")[section] if given else {})
    return validate({section: options}, "configuration")[section]
