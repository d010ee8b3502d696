"""Configuration: package defaults, the shipped configs, files and environment variables."""

from pathlib import Path

import dask
import pytest

from btfdist.config import ConfigError, env_options, load_file, resolve

CONFIGS = sorted((Path(__file__).parents[1] / "configs").glob("*.yaml"))


def test_defaults_are_registered_with_dask():
    assert dask.config.get("btfdist.compress.k") == 120
    with dask.config.set({"btfdist.compress.k": 7}):
        assert resolve("compress")["k"] == 7   # read at call time, not at import


@pytest.mark.parametrize("path", CONFIGS, ids=[p.name for p in CONFIGS])
def test_shipped_configs_are_valid(path):
    assert load_file(path)


def test_precedence_file_then_environment_then_explicit(tmp_path, monkeypatch):
    f = tmp_path / "c.yaml"
    f.write_text("compress:\n  k: 10\n  iters: 4\n")
    assert resolve("compress", config_file=f)["k"] == 10
    monkeypatch.setenv("BTFDIST_COMPRESS__K", "11")
    assert resolve("compress", config_file=f)["k"] == 11
    assert resolve("compress", {"k": 12}, config_file=f)["k"] == 12
    assert resolve("compress", {"k": None}, config_file=f)["iters"] == 4


@pytest.mark.parametrize("text, match", [
    ("compress:\n  kk: 1\n", "unknown key compress.kk"),
    ("compres:\n  k: 1\n", "unknown section 'compres'"),
    ("compress:\n  k: ten\n", "compress.k must be int, got 'ten'"),
    ("compress:\n  overwrite: 1\n", "compress.overwrite must be bool"),
    ("cluster:\n  gpu: yes please\n", "cluster.gpu must be bool"),
    ("compress: [1, 2]\n", "section 'compress' must be a mapping"),
    ("compress:\n  k: [1\n", "not valid YAML"),
])
def test_bad_files(tmp_path, text, match):
    f = tmp_path / "bad.yaml"
    f.write_text(text)
    with pytest.raises(ConfigError, match=match):
        load_file(f)


def test_bad_environment_variable():
    with pytest.raises(ConfigError, match="unknown key compress.kay"):
        env_options({"BTFDIST_COMPRESS__KAY": "3"})
    with pytest.raises(ConfigError, match="expected BTFDIST_<SECTION>__<KEY>"):
        env_options({"BTFDIST_K": "3"})
