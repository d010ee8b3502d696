"""Configuration: package defaults, the shipped configs, files and environment variables."""

from pathlib import Path

import dask
import pytest

from btfdist.errors import ConfigError
from btfdist.config import env_options, load_file, resolve

# Option files for compress/evaluate; sweep definitions (a top-level `tradeoff:` section, read by
# btfdist.bench.tradeoff) are checked in tests/bench/test_tradeoff.py.
CONFIGS = [p for p in sorted((Path(__file__).parents[1] / "configs").glob("*.yaml"))
           if not p.read_text().lstrip("#\n ").startswith("tradeoff:") and "\ntradeoff:" not in p.read_text()]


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


def test_every_key_has_one_constraint_and_the_defaults_meet_them():
    from btfdist.config import DEFAULTS, OPTIONS, validate

    assert {s: set(v) for s, v in OPTIONS.items()} == {s: set(v) for s, v in DEFAULTS["btfdist"].items()}
    assert validate(DEFAULTS["btfdist"], "btfdist.yaml") == DEFAULTS["btfdist"]


@pytest.mark.parametrize("variable, text, expected", [
    ("BTFDIST_COMPRESS__OVERWRITE", "yes", True),
    ("BTFDIST_COMPRESS__OVERWRITE", "No", False),
    ("BTFDIST_COMPRESS__OVERWRITE", "1", True),
    ("BTFDIST_COMPRESS__OVERWRITE", "0", False),
    ("BTFDIST_CLUSTER__GPU", "true", True),
    ("BTFDIST_CLUSTER__PROGRESS", "FALSE", False),
    ("BTFDIST_CLUSTER__SCHEDULER", "no", "no"),            # a string key keeps the text, whatever it reads as
    ("BTFDIST_CLUSTER__SCHEDULER", "null", None),          # null only where the key allows it
    ("BTFDIST_CLUSTER__MEMORY_LIMIT", "4GiB", "4GiB"),
    ("BTFDIST_CLUSTER__MEMORY_LIMIT", "2000000000", 2000000000),
    ("BTFDIST_CLUSTER__TIMEOUT", "2.5", 2.5),
    ("BTFDIST_COMPRESS__KEEP", "none", None),
    ("BTFDIST_COMPRESS__K", "64", 64),
])
def test_environment_values_are_parsed_by_the_keys_type(variable, text, expected):
    section, key = variable[len("BTFDIST_"):].lower().split("__")
    got = env_options({variable: text})[section][key.replace("_", "-")]
    assert got == expected and type(got) is type(expected)


@pytest.mark.parametrize("variable, text, match", [
    ("BTFDIST_CLUSTER__WORKERS", "0", r"environment variable BTFDIST_CLUSTER__WORKERS: cluster.workers must be at least 1"),
    ("BTFDIST_CLUSTER__THREADS_PER_WORKER", "0", r"cluster.threads_per_worker must be at least 1, got 0"),
    ("BTFDIST_COMPRESS__ITERS", "0", r"compress.iters must be at least 1, got 0 \(with 0 EM iterations"),
    ("BTFDIST_COMPRESS__SEED", "-3", r"compress.seed must be at least 0, got -3"),
    ("BTFDIST_COMPRESS__BLOCK_COLS", "0", r"compress.block_cols must be at least 1, got 0"),
    ("BTFDIST_COMPRESS__SPLIT_EVERY", "1", r"compress.split_every must be at least 2, got 1"),
    ("BTFDIST_CLUSTER__TIMEOUT", "-1", r"cluster.timeout must be greater than 0, got -1.0"),
    ("BTFDIST_CLUSTER__TIMEOUT", "inf", r"cluster.timeout must be a finite number"),
    ("BTFDIST_CLUSTER__PAUSE_TIMEOUT", "0", r"cluster.pause_timeout must be greater than 0"),
    ("BTFDIST_COMPRESS__K", "6.5", r"must be int, got '6.5'"),
    ("BTFDIST_COMPRESS__K", "null", r"compress.k must be int, got 'null'"),
    ("BTFDIST_COMPRESS__DTYPE", "float16", r"compress.dtype must be one of float32, float64, got 'float16'"),
    ("BTFDIST_COMPRESS__OVERWRITE", "2", r"must be a boolean \(true/false, yes/no, 1/0\), got '2'"),
    ("BTFDIST_CLUSTER__MEMORY_LIMIT", "-4GiB", r"cluster.memory_limit must be"),
])
def test_environment_values_out_of_range_are_named(variable, text, match):
    with pytest.raises(ConfigError, match=match):
        env_options({variable: text})


@pytest.mark.parametrize("section, given, match", [
    ("compress", {"iters": 0}, r"arguments: compress.iters must be at least 1, got 0 \(with 0 EM iterations each "
                               r"block's basis is the span of its random start"),
    ("compress", {"k": 2.5}, r"compress.k must be int, got 2.5"),
    ("cluster", {"workers": 0}, r"cluster.workers must be at least 1"),
    ("cluster", {"memory_limit": "lots"}, r"cluster.memory.limit must be a size like 4GiB"),
])
def test_explicit_options_go_through_the_same_table(section, given, match):
    with pytest.raises(ConfigError, match=match):
        resolve(section, given)


def test_values_set_through_dask_config_are_checked_too():
    with dask.config.set({"btfdist.compress.iters": 0}), pytest.raises(ConfigError, match="iters must be at least 1"):
        resolve("compress")


def test_numpy_integers_are_integers():
    import numpy as np

    assert resolve("compress", {"k": np.int64(7)})["k"] == 7 and type(resolve("compress", {"k": np.int64(7)})["k"]) is int


def test_make_client_checks_its_arguments_before_starting_anything():
    from btfdist.errors import ClusterError
    from btfdist.runtime.client import make_client

    with pytest.raises(ConfigError, match="make_client: cluster.workers must be at least 1, got 0"):
        make_client(workers=0)
    with pytest.raises(ClusterError, match=r"tls://127.0.0.1:9 speaks TLS, but no TLS security configuration"):
        make_client(scheduler="tls://127.0.0.1:9")


def _alias_bomb(levels: int = 9) -> str:
    """A "billion laughs" config: each level a list of nine aliases of the one before, 9**levels strings
    once expanded, under a key the table knows (so the value reaches the checks and their message)."""
    lines = ["cluster:", "  workers:", "    - &l0 [" + ", ".join(['"lol"'] * 9) + "]"]
    lines += [f"    - &l{i} [" + ", ".join([f"*l{i - 1}"] * 9) + "]" for i in range(1, levels)]
    return "\n".join(lines) + "\n"


def test_a_yaml_alias_bomb_is_one_line_that_does_not_echo_it(tmp_path):
    # Issue 19 item 11: as users run it, under a 2 GiB address-space limit (where repr of the expanded value
    # would raise MemoryError) and a timeout (where it would run for hours).
    import resource

    from _helpers import assert_one_error_line, env_with, run_cli, synth, tree_hash

    raw = synth(tmp_path / "raw.zarr")
    config = tmp_path / "bomb.yaml"
    config.write_text(_alias_bomb())
    before = tree_hash(raw), tree_hash(config)

    def limit():
        resource.setrlimit(resource.RLIMIT_AS, (2 * 2**30, 2 * 2**30))

    r = run_cli("compress", raw, tmp_path / "out.zarr", "-k", 2, "--config", config, env=env_with(tmp_path),
                preexec_fn=limit, timeout=120)
    assert r.returncode == 1, r.stderr
    line = assert_one_error_line(r.stderr, rf"config file {config} holds more than 100000 values once its YAML "
                                           r"aliases are expanded \(an alias bomb\?\)")
    assert "lol" not in r.stderr and len(line) < 300
    assert (tree_hash(raw), tree_hash(config)) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bomb.yaml", "raw.zarr"]   # no output, no log


@pytest.mark.parametrize("value", [
    "[" + ", ".join(["[" + ", ".join(["1"] * 50) + "]"] * 50) + "]",   # a big nested value
    '"' + "x" * 5000 + '"',                                           # a long string
])
def test_a_bad_value_is_echoed_cut_short(tmp_path, value):
    f = tmp_path / "big.yaml"
    f.write_text(f"cluster:\n  workers: {value}\n")
    with pytest.raises(ConfigError, match=r"cluster.workers must be int or null, got ") as info:
        load_file(f)
    # the echoed value is cut to about 80 characters (reprlib); the file's path, which names the file, is not
    message = str(info.value)
    assert message.startswith(f"{f}: ") and len(message) - len(str(f)) < 130, message


def test_a_config_that_is_not_utf8_names_the_file(tmp_path):
    f = tmp_path / "latin1.yaml"
    f.write_bytes("compress:\n  k: 2  # Größe\n".encode("latin-1"))
    with pytest.raises(ConfigError, match=rf"config file {f} is not UTF-8 text \(byte \d+: invalid start byte\)"):
        load_file(f)


def test_a_config_file_too_big_to_be_one_is_refused_unread(tmp_path):
    f = tmp_path / "huge.yaml"
    f.write_text("compress:\n  k: 2\n" + "#" * 2**20 + "\n")
    with pytest.raises(ConfigError, match=rf"config file {f} is \d+ bytes, more than a config file needs"):
        load_file(f)
