"""Bad input never costs data: one table of bad inputs across the CLI, each checked the same way.

For every case: a non-zero exit, exactly one line on stderr that starts with ``error:`` and names the cause,
the input's bytes unchanged (hashed before and after), and nothing left where the output would have gone
(neither the output nor a hidden temporary sibling). README.md's "Bad input" table lists the same cases.
"""

import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import xarray as xr
import zarr
from _helpers import tree_hash
from click.testing import CliRunner

from btfdist.model.layout import make_dataset
from btfdist.io.stores import write_btf
from btfdist.cli import main

SHAPE = (3, 4, 3, 8, 6)


def _dataset(rng, data=None):
    nv, nl, nc, ny, nx = SHAPE
    data = rng.uniform(0.1, 1.0, SHAPE).astype(np.float32) if data is None else data
    return make_dataset(data, np.linspace(0, 60, nv), np.zeros(nv), np.linspace(0, 75, nl), np.linspace(-90, 90, nl))


def _raw(tmp, rng, name="raw.zarr", data=None):
    return write_btf(_dataset(rng, data), tmp / name, tile=(4, 6))


def _raw_with(tmp, rng, value):
    data = rng.uniform(0.1, 1.0, SHAPE).astype(np.float32)
    data[1, 2, 0, 5, 3] = value
    return _raw(tmp, rng, data=data)


def _xarray_store(tmp, ds, name="raw.zarr", encoding=None):
    path = tmp / name
    ds.to_zarr(path, zarr_format=3, consolidated=False, encoding=encoding)
    return path


# One compressed store written by `btfdist compress` for the module (on the first case that needs one); each case
# gets its own copy.
_COMPRESSED = {}


@pytest.fixture(autouse=True, scope="module")
def _compressed_store_folder(tmp_path_factory):
    _COMPRESSED["folder"] = tmp_path_factory.mktemp("compressed")
    yield
    _COMPRESSED.clear()


def _compressed(tmp, rng):
    template = _COMPRESSED["folder"] / "c.zarr"
    if not template.exists():
        raw = _raw(_COMPRESSED["folder"], rng, "src.zarr")
        r = CliRunner().invoke(main, ["compress", str(raw), str(template), "-k", "2", "--workers", "1"])
        assert r.exit_code == 0, r.output
        shutil.rmtree(raw)
    return Path(shutil.copytree(template, tmp / "c.zarr", symlinks=True))


def _dfmf(tmp, rng):
    from btfdist.io.dfmf import export_dfmf

    return export_dfmf(xr.open_zarr(_compressed(tmp, rng), consolidated=False), tmp / "c.dfmf")


def _case_nan(tmp, rng):
    raw = _raw_with(tmp, rng, np.nan)
    return ["compress", raw, tmp / "out.zarr", "-k", "2", "--workers", "1"], [raw], tmp / "out.zarr", \
        r"contains 1 non-finite value\(s\); the first is NaN at view 1, light 2, channel 0, texel y=5, x=3"


def _case_inf(tmp, rng):
    raw = _raw_with(tmp, rng, -np.inf)
    return ["compress", raw, tmp / "out.zarr", "-k", "2", "--workers", "1"], [raw], tmp / "out.zarr", \
        r"the first is -Inf at view 1, light 2, channel 0, texel y=5, x=3"


def _case_int_dtype(tmp, rng):
    ds = _dataset(rng)
    raw = _xarray_store(tmp, ds.assign(btf=ds["btf"].astype(np.int32)))
    return ["compress", raw, tmp / "out.zarr", "-k", "2"], [raw], tmp / "out.zarr", r"btf has dtype int32.*astype"


def _case_complex_dtype(tmp, rng):
    ds = _dataset(rng)
    raw = _xarray_store(tmp, ds.assign(btf=ds["btf"].astype(np.complex64)))
    return ["compress", raw, tmp / "out.zarr", "-k", "2"], [raw], tmp / "out.zarr", r"btf has dtype complex64"


def _case_wrong_dims(tmp, rng):
    raw = _xarray_store(tmp, _dataset(rng).rename(view="v"))
    return ["compress", raw, tmp / "out.zarr", "-k", "2"], [raw], tmp / "out.zarr", r"btf has dims .*'v'.*expected"


def _case_missing_coordinate(tmp, rng):
    raw = _xarray_store(tmp, _dataset(rng).drop_vars("light_phi"))
    return ["compress", raw, tmp / "out.zarr", "-k", "2"], [raw], tmp / "out.zarr", r"missing coordinate 'light_phi'"


def _case_directions_do_not_match(tmp, rng):
    raw = _raw(tmp, rng)
    group = zarr.open_group(str(raw), mode="r+")
    attrs = dict(group["view_theta"].attrs)
    del group["view_theta"]
    arr = group.create_array("view_theta", shape=(5,), dtype="float64", dimension_names=["view"])
    arr[:] = np.arange(5.0)
    arr.attrs.update(attrs)
    return ["compress", raw, tmp / "out.zarr", "-k", "2"], [raw], tmp / "out.zarr", r"(conflicting sizes|view)"


# A store whose chunks split the light axis is no longer bad input: it is read directly (issue 19 item 18,
# tests/io/test_plain_xarray_store.py).


def _case_k_zero(tmp, rng):
    raw = _raw(tmp, rng)
    return ["compress", raw, tmp / "out.zarr", "-k", "0"], [raw], tmp / "out.zarr", r"Invalid value for '-k'"


def _case_k_too_large(tmp, rng):
    raw = _raw(tmp, rng)
    return ["compress", raw, tmp / "out.zarr", "-k", "37"], [raw], tmp / "out.zarr", \
        r"k=37 is larger than min\(m, n\) = min\(36, 48\) = 36"


def _case_block_cols_zero(tmp, rng):
    raw = _raw(tmp, rng)
    return ["compress", raw, tmp / "out.zarr", "-k", "2", "--block-cols", "0"], [raw], tmp / "out.zarr", \
        r"Invalid value for '--block-cols'"


def _case_missing_store(tmp, rng):
    return ["compress", tmp / "nothing.zarr", tmp / "out.zarr", "-k", "2"], [], tmp / "out.zarr", \
        r"nothing.zarr does not exist"


def _case_empty_store(tmp, rng):
    (tmp / "empty.zarr").mkdir()
    return ["compress", tmp / "empty.zarr", tmp / "out.zarr", "-k", "2"], [tmp / "empty.zarr"], tmp / "out.zarr", \
        r"is not a Zarr store"


def _case_corrupted_metadata(tmp, rng):
    raw = _raw(tmp, rng)
    (raw / "btf" / "zarr.json").write_text("{ not json")
    return ["compress", raw, tmp / "out.zarr", "-k", "2"], [raw], tmp / "out.zarr", r"cannot be opened"


def _case_truncated_chunk(tmp, rng):
    raw = _raw(tmp, rng)
    chunk = sorted((raw / "btf" / "c").rglob("*"))[-1]
    chunk.write_bytes(chunk.read_bytes()[:20])
    return ["compress", raw, tmp / "out.zarr", "-k", "2", "--workers", "1"], [raw], tmp / "out.zarr", \
        r"chunk btf/c/0/0/0/1/0 .*cannot read .*the store is damaged"


def _case_output_under_a_file(tmp, rng):
    raw = _raw(tmp, rng)
    (tmp / "afile").write_text("x")
    return ["compress", raw, tmp / "afile" / "out.zarr", "-k", "2"], [raw, tmp / "afile"], \
        tmp / "afile" / "out.zarr", r"is not a directory"


def _case_existing_output(tmp, rng):
    raw = _raw(tmp, rng)
    out = _raw(tmp, rng, "out.zarr")
    return ["compress", raw, out, "-k", "2"], [raw, out], None, r"out.zarr already exists; pass overwrite=True"


def _case_output_is_the_input(tmp, rng):
    raw = _raw(tmp, rng)
    return ["compress", raw, raw, "-k", "2", "--overwrite"], [raw], None, r"raw.zarr: it is the input .*raw.zarr"


def _case_output_inside_the_input(tmp, rng):
    raw = _raw(tmp, rng)
    return ["compress", raw, raw / "sub.zarr", "-k", "2"], [raw], raw / "sub.zarr", \
        r"raw.zarr/sub.zarr: it lies inside the input .*raw.zarr"


def _case_overwrite_a_store_btfdist_did_not_write(tmp, rng):
    raw = _raw(tmp, rng)
    theirs = _xarray_store(tmp, _dataset(rng), "theirs.zarr")
    return ["compress", raw, theirs, "-k", "2", "--overwrite"], [raw, theirs], None, \
        r"refusing to overwrite .*theirs.zarr: btfdist did not write it"


def _case_overwrite_a_store_holding_other_files(tmp, rng):
    raw = _raw(tmp, rng)
    mine = _raw(tmp, rng, "mine.zarr")
    (mine / "notes.txt").write_text("precious")
    return ["compress", raw, mine, "-k", "2", "--overwrite"], [raw, mine], None, \
        r"mine.zarr: it holds files that are not part of its Zarr store \(notes.txt\)"


def _case_export_inside_the_compressed_store(tmp, rng):
    comp = _compressed(tmp, rng)
    return ["export-dfmf", comp, comp / "x.btf"], [comp], comp / "x.btf", r"c.zarr/x.btf: it lies inside the input"


def _case_config_unknown_key(tmp, rng):
    raw = _raw(tmp, rng)
    (tmp / "c.yaml").write_text("compress:\n  kay: 3\n")
    return ["compress", raw, tmp / "out.zarr", "--config", tmp / "c.yaml"], [raw, tmp / "c.yaml"], tmp / "out.zarr", \
        r"unknown key compress.kay"


def _case_config_wrong_type(tmp, rng):
    raw = _raw(tmp, rng)
    (tmp / "c.yaml").write_text("cluster:\n  workers: two\n")
    return ["compress", raw, tmp / "out.zarr", "-k", "2", "--config", tmp / "c.yaml"], [raw, tmp / "c.yaml"], \
        tmp / "out.zarr", r"cluster.workers must be int or null, got 'two'"


def _case_scheduler_not_answering(tmp, rng):
    raw = _raw(tmp, rng)
    return ["compress", raw, tmp / "out.zarr", "-k", "2", "--scheduler", "tcp://127.0.0.1:9", "--timeout", "2"], \
        [raw], tmp / "out.zarr", r"no Dask scheduler answered at tcp://127.0.0.1:9 within 2 s"


def _case_scheduler_and_file(tmp, rng):
    raw = _raw(tmp, rng)
    (tmp / "s.json").write_text("{}")
    return ["compress", raw, tmp / "out.zarr", "-k", "2", "--scheduler", "tcp://127.0.0.1:9",
            "--scheduler-file", tmp / "s.json"], [raw], tmp / "out.zarr", r"not both"


def _case_decode_out_of_range(tmp, rng):
    comp = _compressed(tmp, rng)
    return ["decode", comp, tmp / "d.png", "--view", "3", "--light", "0"], [comp], tmp / "d.png", \
        r"view 3 is out of range \[0, 3\)"


def _case_decode_bad_range(tmp, rng):
    comp = _compressed(tmp, rng)
    return ["decode", comp, tmp / "d.npy", "--y", "a:b"], [comp], tmp / "d.npy", r"'a:b' is not an index or a range"


def _case_dfmf_truncated(tmp, rng):
    src = _dfmf(tmp, rng)
    src.write_bytes(src.read_bytes()[:-7])
    return ["import-dfmf", src, tmp / "out.zarr"], [src], tmp / "out.zarr", r"(truncated|ends|short|bytes)"


def _case_dfmf_wrong_signature(tmp, rng):
    src = tmp / "bad.dfmf"
    src.write_bytes(b"!DFMF07XYZ" + bytes(200))
    return ["import-dfmf", src, tmp / "out.zarr"], [src], tmp / "out.zarr", r"signature"


def _case_export_of_a_raw_store(tmp, rng):
    raw = _raw(tmp, rng)
    return ["export-dfmf", raw, tmp / "o.dfmf"], [raw], tmp / "o.dfmf", r"(compressed|U|no variable)"


def _case_truncated_image(tmp, rng):
    import imageio.v3 as iio

    src = tmp / "images"
    src.mkdir()
    for tv in (0, 15):
        for tl in (0, 30):
            iio.imwrite(src / f"tl{tl:03d}_pl000_tv{tv:03d}_pv000.png",
                        rng.integers(0, 255, (4, 5, 3), dtype=np.uint8))
    bad = src / "tl030_pl000_tv015_pv000.png"
    bad.write_bytes(bad.read_bytes()[:30])
    return ["import-images", src, tmp / "out.zarr"], [src], tmp / "out.zarr", r"tl030_pl000_tv015_pv000.png"


def _case_evaluate_mismatch(tmp, rng):
    comp = _compressed(tmp, rng)
    ds = _dataset(rng)
    other = write_btf(ds.isel(x=slice(0, 4)), tmp / "other.zarr", tile=(4, 4))
    return ["evaluate", other, comp, "--workers", "1"], [other, comp], None, r"does not match the raw BTF"


CASES = {name[len("_case_"):]: fn for name, fn in sorted(globals().items()) if name.startswith("_case_")}


def test_every_command_that_reads_a_file_has_bad_input_cases(tmp_path, rng):
    """Each command that reads a user's file (store, DFMF file, image folder) is exercised with bad input
    here; synth, show and demo are covered by tests/cli/test_cli_data.py."""
    commands = set()
    for name, case in CASES.items():
        folder = tmp_path / name
        folder.mkdir()
        commands.add(case(folder, rng)[0][0])
    assert commands == {"compress", "evaluate", "decode", "export-dfmf", "import-dfmf", "import-images"}


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_input(case, tmp_path, rng):
    argv, inputs, out, message = CASES[case](tmp_path, rng)
    before = {p: tree_hash(Path(p)) for p in inputs}
    siblings = set(tmp_path.iterdir())
    result = CliRunner().invoke(main, [str(a) for a in argv])
    assert result.exit_code != 0
    # Progress lines of a run that had started may come first; the error itself is exactly one line, last.
    lines = result.stderr.strip().splitlines()
    errors = [line for line in lines if "error" in line.lower() or "Traceback" in line]
    assert len(errors) == 1 and lines[-1] == errors[0] and errors[0].startswith("error: "), result.stderr
    assert re.search(message, errors[0]), errors[0]
    for p, digest in before.items():
        assert tree_hash(Path(p)) == digest, f"{p} changed"
    if out is not None:
        assert not Path(out).exists()
    left = {p for p in tmp_path.iterdir() if p not in siblings}
    assert not left, f"left behind: {left}"
    parent = Path(out).parent if out is not None else tmp_path
    hidden = [p for p in parent.iterdir() if p.name.startswith(".")] if parent.is_dir() else []
    assert not hidden, f"temporaries left: {hidden}"
