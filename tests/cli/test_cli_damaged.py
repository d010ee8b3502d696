"""A damaged chunk of a compressed or raw store: every command that reads one says so in one line (the store,
the variable and its region, "damaged"), exits 1, leaves the store as it was and writes nothing.

Each command runs as users run it (the console script in a subprocess; ``evaluate`` with worker processes,
so the error crosses from a worker), on a chunk truncated as a failing disk or an interrupted copy leaves it.
"""

from pathlib import Path

import numpy as np
import pytest

from _helpers import all_hidden, assert_one_error_line, compressed_dataset, env_with, raw_dataset, run_cli, tree_hash
from btfdist.io.compressed import write_compressed
from btfdist.io.stores import write_btf


def _truncate_first_chunk(store: Path, name: str) -> None:
    chunk = sorted(p for p in (store / name / "c").rglob("*") if p.is_file())[0]
    chunk.write_bytes(chunk.read_bytes()[:20])


@pytest.fixture(scope="module")
def stores(tmp_path_factory):
    """(folder, raw store, compressed store, compressed store with a damaged U), written once; the commands
    only read them (each test checks that)."""
    folder = tmp_path_factory.mktemp("damaged")
    raw = write_btf(raw_dataset(np.random.default_rng(0)), folder / "raw.zarr")
    comp = write_compressed(compressed_dataset(np.random.default_rng(0)), folder / "comp.zarr")
    _truncate_first_chunk(comp, "V")
    comp_u = write_compressed(compressed_dataset(np.random.default_rng(0)), folder / "comp-u.zarr")
    _truncate_first_chunk(comp_u, "U")
    raw_damaged = write_btf(raw_dataset(np.random.default_rng(0)), folder / "raw-damaged.zarr")
    _truncate_first_chunk(raw_damaged, "btf")
    return folder, raw, comp, comp_u, raw_damaged


# (command, which store is damaged, the variable named) -- OUT is the output each command would write.
CASES = [
    (["evaluate", "{raw}", "{comp}", "--workers", "1"], "comp", "V"),   # V read by the workers
    (["decode", "{comp}", "{out}.npy"], "comp", "V"),
    (["decode", "{comp_u}", "{out}.npy"], "comp_u", "U"),
    (["export-dfmf", "{comp}", "{out}.dfmf"], "comp", "V"),
    (["render", "{comp}", "{out}.png", "--size", "32"], "comp", "V"),
    (["view", "{comp}", "--port", "0"], "comp", "V"),                    # fails before it serves
    (["show", "{raw_damaged}", "{out}.png"], "raw_damaged", "btf"),
    (["render", "{raw_damaged}", "{out}.png", "--size", "32"], "raw_damaged", "btf"),
]


@pytest.mark.parametrize("args, damaged, variable", CASES, ids=[" ".join(c[0][:1] + [c[1]]) for c in CASES])
def test_a_damaged_chunk_is_one_line_naming_the_store_and_the_variable(stores, tmp_path, args, damaged, variable):
    folder, raw, comp, comp_u, raw_damaged = stores
    paths = {"raw": raw, "comp": comp, "comp_u": comp_u, "raw_damaged": raw_damaged}
    before = {name: tree_hash(p) for name, p in paths.items()}
    work, logs = tmp_path / "work", tmp_path / "logs"
    work.mkdir(), logs.mkdir()
    argv = [a.format(out=work / "out", **paths) for a in args]
    r = run_cli(*argv, env=env_with(logs), cwd=work, timeout=120)
    assert r.returncode == 1, r.stderr
    store = paths[damaged]
    assert_one_error_line(r.stderr, rf"{store}: cannot read {variable}\[0:.*; the store is damaged")
    assert {name: tree_hash(p) for name, p in paths.items()} == before
    assert list(work.iterdir()) == []   # no output, no temporaries beside it
    assert all_hidden(folder) == []
