"""btfdist's options through dask.config: package defaults, YAML files and BTFDIST_* variables.

The package YAML is registered with ``dask.config.update_defaults`` at import; values are read at call time
(``dask.config.get("btfdist.compress.k")``), so ``dask.config.set`` and files loaded later take effect.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import dask.config
import yaml

DEFAULTS_PATH = Path(__file__).with_name("btfdist.yaml")
ENV_PREFIX = "BTFDIST_"

with open(DEFAULTS_PATH) as _f:
    DEFAULTS: dict = yaml.safe_load(_f)
dask.config.update_defaults(DEFAULTS)

# Allowed types per key where the default (often None) does not say it.
_TYPES: dict[str, tuple[type, ...]] = {
    "compress.keep": (int, type(None)),
    "compress.block-cols": (int, type(None)),
    "compress.dtype": (str,),
    "cluster.workers": (int, type(None)),
    "cluster.threads-per-worker": (int, type(None)),
    "cluster.memory-limit": (str, int, type(None)),
    "cluster.scheduler": (str, type(None)),
    "cluster.scheduler-file": (str, type(None)),
    "cluster.timeout": (int, float),
}


class ConfigError(ValueError):
    """A configuration file or variable that btfdist cannot use."""


def _allowed(path: str) -> tuple[type, ...]:
    if path in _TYPES:
        return _TYPES[path]
    section, key = path.split(".")
    default = DEFAULTS["btfdist"][section][key]
    return (bool,) if isinstance(default, bool) else (type(default),)


def validate(options: dict, source: str) -> dict:
    """Check a ``{section: {key: value}}`` mapping against the defaults; return it normalized.

    Keys may use ``-`` or ``_``. Raises :class:`ConfigError` naming the source, the key and the fix.
    """
    if not isinstance(options, dict):
        raise ConfigError(f"{source}: expected a mapping of sections (compress, cluster), got {type(options).__name__}")
    out: dict = {}
    known = DEFAULTS["btfdist"]
    for section, values in options.items():
        if section not in known:
            raise ConfigError(f"{source}: unknown section {section!r}; known: {', '.join(known)}")
        if not isinstance(values, dict):
            raise ConfigError(f"{source}: section {section!r} must be a mapping")
        for raw_key, value in values.items():
            key = str(raw_key).replace("_", "-")
            if key not in known[section]:
                raise ConfigError(f"{source}: unknown key {section}.{raw_key}; known: {', '.join(known[section])}")
            types = _allowed(f"{section}.{key}")
            ok = isinstance(value, types) and not (isinstance(value, bool) and bool not in types)
            if not ok and float in types and isinstance(value, int) and not isinstance(value, bool):
                ok = True
            if not ok:
                names = " or ".join("null" if t is type(None) else t.__name__ for t in types)
                raise ConfigError(f"{source}: {section}.{raw_key} must be {names}, got {value!r}")
            out.setdefault(section, {})[key] = value
    return out


def load_file(path) -> dict:
    """Read and validate a YAML config file (with or without the top-level ``btfdist:`` key)."""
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


def env_options(environ=None) -> dict:
    """Options from ``BTFDIST_<SECTION>__<KEY>=value`` variables (values parsed as YAML scalars)."""
    environ = os.environ if environ is None else environ
    found: dict = {}
    for name, raw in environ.items():
        if not name.startswith(ENV_PREFIX):
            continue
        parts = name[len(ENV_PREFIX):].lower().split("__")
        if len(parts) != 2:
            raise ConfigError(f"environment variable {name}: expected {ENV_PREFIX}<SECTION>__<KEY>")
        found.setdefault(parts[0], {})[parts[1]] = yaml.safe_load(raw)
    return validate(found, "environment") if found else {}


def resolve(section: str, overrides: dict | None = None, config_file=None) -> dict[str, Any]:
    """Options of one section: defaults < dask.config < config file < environment < explicit overrides.

    ``overrides`` entries that are None are ignored (an unset CLI option).
    """
    options = dict(dask.config.get(f"btfdist.{section}"))
    layers = []
    if config_file is not None:
        layers.append(load_file(config_file))
    layers.append(env_options())
    for layer in layers:
        options.update(layer.get(section, {}))
    given = {k.replace("_", "-"): v for k, v in (overrides or {}).items() if v is not None}
    options.update(validate({section: given}, "options")[section] if given else {})
    return options
