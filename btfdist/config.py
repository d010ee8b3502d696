"""btfdist's options through dask.config: package defaults, YAML files and BTFDIST_* variables.

The package YAML is registered with ``dask.config.update_defaults`` at import; values are read at call time
(``dask.config.get("btfdist.compress.k")``), so ``dask.config.set`` and files loaded later take effect.

Every value, whether it comes from a file, the environment or an explicit argument, is checked against one
table, :data:`OPTIONS` (type, range, choices), by :func:`validate`.

Environment variables ``BTFDIST_<SECTION>__<KEY>`` are collected by ``donfig.config_obj.collect_env`` (the
library behind ``dask.config``, already a dependency of zarr), at call time, and then checked against
:data:`OPTIONS` like every other layer, so a misspelt key is an error, not an ignored option. One step stays
here: collect_env types values with ``ast.literal_eval`` whatever the key (``yes`` stays a string, ``1``
becomes an int even for a boolean key), so :func:`env_options` re-reads each value by its key's type:
``yes/no/true/false/1/0`` are booleans only for boolean keys, ``null``/``none`` is None only where allowed.
"""

from __future__ import annotations

import math
import numbers
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import dask.config
import yaml

from .linalg._validation import ITERS_REASON

DEFAULTS_PATH = Path(__file__).with_name("btfdist.yaml")
ENV_PREFIX = "BTFDIST_"

with open(DEFAULTS_PATH) as _f:
    DEFAULTS: dict = yaml.safe_load(_f)
dask.config.update_defaults(DEFAULTS)



class ConfigError(ValueError):
    """A configuration file or variable that btfdist cannot use."""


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


def _below_one(value) -> str | None:
    """None if a stopping tolerance (the sine of a principal angle) is below 1, else why not."""
    return None if value < 1 else "below 1 (it is the sine of a principal angle)"


@dataclass(frozen=True)
class Option:
    """What one key accepts.

    Parameters
    ----------
    kind : {int, float, bool, str, dict, "size"}
        The value's type; ``float`` also takes an integer, ``"size"`` a memory size (str or int bytes).
    nullable : bool
        Whether ``null`` (None) is allowed.
    minimum : number, optional
        Smallest allowed value (excluded when ``exclusive``).
    exclusive : bool
        Whether ``minimum`` itself is excluded.
    choices : tuple of str
        The allowed strings, when there are only a few.
    why : str
        Said after a range error: why the bound is there.
    check : callable, optional
        Further check of a value of the right kind: returns None when it is fine, else what the value must
        be (for the message).
    """

    kind: Any
    nullable: bool = False
    minimum: float | None = None
    exclusive: bool = False
    choices: tuple = ()
    why: str = ""
    check: Callable[[Any], str | None] | None = None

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
        else:
            names = [self.kind.__name__]
        return " or ".join(names + (["null"] if self.nullable else []))


# The one table of what every key accepts (keys as in btfdist.yaml).
OPTIONS: dict[str, dict[str, Option]] = {
    "compress": {
        "k": Option(int, minimum=1),
        "iters": Option(int, minimum=1, why=ITERS_REASON),
        "tol": Option(float, nullable=True, minimum=0, check=_below_one),
        "oversample": Option(int, minimum=0),
        "solver": Option(str, choices=("em", "randomized", "exact")),
        "v": Option(str, choices=("projection", "one-pass")),
        "keep": Option(int, nullable=True, minimum=1),
        "split-every": Option(int, minimum=2),
        "merge": Option(str, choices=("tree", "sequential")),
        "seed": Option(int, minimum=0, why="seeds of NumPy's SeedSequence are non-negative"),
        "block-cols": Option(int, nullable=True, minimum=1),
        "dtype": Option(str, choices=("float32", "float64")),
        "overwrite": Option(bool),
        "tf32": Option(bool),
        "reader": Option(str, choices=("auto", "zarr")),
        "checkpoint": Option(bool),
        "resume": Option(bool),
    },
    "cluster": {
        "workers": Option(int, nullable=True, minimum=1),
        "threads-per-worker": Option(int, nullable=True, minimum=1),
        "memory-limit": Option("size", nullable=True, check=_memory_limit),
        "scheduler": Option(str, nullable=True),
        "scheduler-file": Option(str, nullable=True),
        "gpu": Option(bool),
        "timeout": Option(float, minimum=0, exclusive=True),
        "progress": Option(bool),
        "host": Option(str),
        "dashboard-address": Option(str, nullable=True),
        "pause-timeout": Option(float, minimum=0, exclusive=True),
        # Batch-system workers (dask-jobqueue); keys checked by btfdist.cluster.jobqueue_cluster.
        "jobqueue": Option(dict, nullable=True),
        # TLS (tls:// addresses): distributed's security settings, as files.
        "tls-ca-file": Option(str, nullable=True),
        "tls-cert": Option(str, nullable=True),
        "tls-key": Option(str, nullable=True),
    },
    # What a job (jobs/compress.py, `btfdist compress --config FILE`) compresses.
    "job": {
        "input": Option(str, nullable=True),
        "output": Option(str, nullable=True),
    },
}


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
            raise ConfigError(f"{where} must be a finite number, got {value!r}")
    elif kind is dict:
        ok = isinstance(value, dict)
    elif kind == "size":
        ok = (isinstance(value, str) or isinstance(value, numbers.Integral)) and not isinstance(value, bool)
        value = int(value) if ok and not isinstance(value, str) else value
    else:
        ok = isinstance(value, str)
    if not ok:
        raise ConfigError(f"{where} must be {option.describe()}, got {value!r}")
    if option.choices and value not in option.choices:
        raise ConfigError(f"{where} must be one of {', '.join(option.choices)}, got {value!r}")
    if option.minimum is not None and (value <= option.minimum if option.exclusive else value < option.minimum):
        bound = f"greater than {option.minimum:g}" if option.exclusive else f"at least {option.minimum:g}"
        why = f" ({option.why})" if option.why else ""
        raise ConfigError(f"{where} must be {bound}, got {value!r}{why}")
    if option.check is not None:
        problem = option.check(value)
        if problem:
            raise ConfigError(f"{where} must be {problem}, got {value!r}")
    return value


def validate(options: dict, source: str) -> dict:
    """Check a ``{section: {key: value}}`` mapping against :data:`OPTIONS`; return it normalized.

    Keys may use ``-`` or ``_``. Raises :class:`ConfigError` naming the source, the key and the fix.

    Parameters
    ----------
    options : dict
        Sections (``compress``, ``cluster``) of key/value pairs, as in ``btfdist.yaml``.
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
    btfdist.config.ConfigError: example: cluster.workers must be at least 1, got 0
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
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"config file {path} is not valid YAML: {str(exc).splitlines()[0]}") from None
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
