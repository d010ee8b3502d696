"""`btfdist synth` and `btfdist show`: help, success, and one-line errors for bad input."""

import hashlib
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from btfdist.io.stores import open_btf
from btfdist.cli import main


def tree_digest(path) -> str:
    """SHA-256 over a store's file names and bytes: equal digests mean the store was not touched."""
    digest = hashlib.sha256()
    for f in sorted(p for p in Path(path).rglob("*") if p.is_file()):
        digest.update(str(f.relative_to(path)).encode() + f.read_bytes())
    return digest.hexdigest()


@pytest.fixture
def run():
    runner = CliRunner()

    def invoke(*args):
        return runner.invoke(main, [str(a) for a in args])

    return invoke


def _one_error_line(result):
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("error: ")
    assert "Traceback" not in result.output
    return lines[0]


@pytest.mark.parametrize("args", [["--help"], ["synth", "--help"], ["show", "--help"], ["-h"]])
def test_help(run, args):
    result = run(*args)
    assert result.exit_code == 0
    assert "Usage: " in result.stdout


def test_material_choices_match_the_library():
    from btfdist.synth.materials import MATERIALS

    option = next(p for p in main.commands["synth"].params if p.name == "material")
    assert list(option.type.choices) == list(MATERIALS)


def test_synth_then_show(run, tmp_path):
    store = tmp_path / "brick.zarr"
    result = run("synth", store, "--material", "gravel", "--size", 6, "--seed", 3, "--noise", 0.01)
    assert result.exit_code == 0, result.output
    assert result.stdout.strip() == f"wrote {store}"
    ds = open_btf(store)
    assert ds["btf"].shape == (81, 81, 3, 6, 6)
    assert ds.attrs["synth_material"] == "gravel" and ds.attrs["synth_seed"] == 3
    assert ds.attrs["synth_noise"] == 0.01
    before = tree_digest(store)
    png = tmp_path / "sheet.png"
    result = run("show", store, png, "--max-texels", 16)
    assert result.exit_code == 0, result.output
    assert png.read_bytes()[:4] == b"\x89PNG"
    assert tree_digest(store) == before


def test_synth_existing_output(run, tmp_path):
    store = tmp_path / "b.zarr"
    assert run("synth", store, "--size", 3).exit_code == 0
    before = tree_digest(store)
    result = run("synth", store, "--size", 4)
    assert result.exit_code == 1
    assert "already exists" in _one_error_line(result)
    assert tree_digest(store) == before
    result = run("synth", store, "--size", 4, "--overwrite", "--float16", "--no-shadows")
    assert result.exit_code == 0, result.output
    ds = open_btf(store)
    assert ds["btf"].shape[3:] == (4, 4) and ds["btf"].dtype == np.float16
    assert ds.attrs["synth_shadows"] is False


@pytest.mark.parametrize("args, message", [
    (["synth", "{tmp}/x.zarr", "--material", "marble"], "Invalid value for '--material'"),
    (["synth", "{tmp}/x.zarr", "--size", "0"], "Invalid value for '--size'"),
    (["synth", "{tmp}/x.zarr", "--sampling", "ubo1999"], "Invalid value for '--sampling'"),
    (["synth", "{tmp}/x.zarr", "--noise", "-1"], "Invalid value for '--noise'"),
    (["synth"], "Missing argument 'OUT'"),
    (["show", "{tmp}/missing.zarr", "{tmp}/x.png"], "missing.zarr does not exist"),
    (["show", "{tmp}", "{tmp}/x.png"], "is not a Zarr store"),
    (["frobnicate"], "No such command 'frobnicate'"),
])
def test_bad_input(run, tmp_path, args, message):
    result = run(*[a.format(tmp=tmp_path) for a in args])
    assert result.exit_code != 0
    assert message in _one_error_line(result)
    assert list(tmp_path.iterdir()) == []  # nothing written


def test_real_process(tmp_path):
    """The console entry point in a real interpreter: success, then bad input on stderr, no traceback."""
    store = tmp_path / "g.zarr"
    command = [sys.executable, "-m", "btfdist.cli"]
    ok = subprocess.run([*command, "synth", str(store), "--size", "2"], capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0, ok.stderr
    assert open_btf(store)["btf"].shape == (81, 81, 3, 2, 2)
    bad = subprocess.run([*command, "synth", str(store)], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 1
    assert bad.stderr.strip().splitlines() == [
        f"error: {store} already exists; pass overwrite=True (CLI: --overwrite) to replace it"
    ]
