"""``btfdist render`` and ``btfdist view`` as users run them (issue 21): real Zarr stores written by ``btfdist
synth`` and the library's compress, PNG/EXR/GIF/MP4 files read back, the viewer's server over HTTP on 127.0.0.1,
and bad input giving one ``error:`` line with nothing written. The console script runs in a subprocess where the
process is the point (the entry point itself, signals, a file-size limit); the rest through click's CliRunner
on the same error path (``_helpers.cli``)."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import urllib.request

import numpy as np
import pytest

from _helpers import BIN, assert_one_error_line, cli, run_cli
from btfdist.model.directions import to_vectors


@pytest.fixture(scope="module")
def stores(tmp_path_factory):
    """A raw brick store (``btfdist synth``) and its k = 12 compression (btfdist.compress, threads)."""
    import btfdist
    from btfdist.runtime.client import make_client

    folder = tmp_path_factory.mktemp("render")
    raw = folder / "raw.zarr"
    r = cli("synth", raw, "--size", 16)
    assert r.exit_code == 0, r.stderr
    client = make_client(workers=1, threads_per_worker=2, dashboard=False)
    try:
        btfdist.compress(raw, folder / "c.zarr", k=12, client=client)
    finally:
        client.close()
    return folder, raw, folder / "c.zarr"


def test_render_png_is_the_library_rendering(stores, tmp_path):
    from btfdist.io.compressed import open_compressed
    from btfdist.viz.pictures import pixels
    from btfdist.viz.render import render

    _, raw, comp = stores
    out = tmp_path / "sphere.png"
    r = run_cli("render", comp, out, "--size", 64, "--light", "40,20", "--view", "10,-30", "--exposure", 8, "--json")
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert info["exposure"] == 8
    import imageio.v3 as iio

    png = iio.imread(out)
    ref = pixels(render(open_compressed(comp), size=64, light=(40, 20), view=(10, -30)).rgb(), 8.0)
    assert png.shape == (64, 64, 3) and np.array_equal(png, ref)
    assert png[32, 32].sum() > 0 and png[0, 0].sum() == 0        # the sphere in the middle, black corners


def test_frontal_plane_at_texel_resolution_is_the_decoded_image(stores, tmp_path):
    """A frontal plane with size = nx puts pixel centres on texel centres: the render is btfdist decode's
    picture (image row 0 is y = 0) at the sampled view and light."""
    from btfdist.io.compressed import open_compressed
    from btfdist.model.decode import decode
    from btfdist.viz.pictures import pixels

    _, _, comp = stores
    ds = open_compressed(comp)
    il = int(np.argmax(to_vectors(ds["light_theta"].values, ds["light_phi"].values) @ to_vectors(45, 60)))
    lt, lp = float(ds["light_theta"][il]), float(ds["light_phi"][il])
    out = tmp_path / "plane.png"
    r = cli("render", comp, out, "--shape", "plane", "--size", 16, "--light", f"{lt},{lp}", "--view", "0,0",
                "--exposure", 5)
    assert r.exit_code == 0, r.stderr
    import imageio.v3 as iio

    decoded = decode(ds, view=0, light=il).values[0, 0]          # (channel, y, x), view 0 is the normal
    assert np.array_equal(iio.imread(out), pixels(np.moveaxis(decoded, 0, -1), 5.0))


def test_render_against_raw_writes_the_comparison_and_the_numbers(stores, tmp_path):
    _, raw, comp = stores
    out, exr = tmp_path / "cmp.png", tmp_path / "cmp.exr"
    r = cli("render", comp, out, "--raw", raw, "--size", 48, "--exr", exr, "--json")
    assert r.exit_code == 0, r.stderr
    info = json.loads(r.stdout)
    assert 0 < info["rmse"] <= info["max"] and 0 < info["relative_rmse"] < 0.1 and info["pixels"] > 500
    import OpenEXR
    import imageio.v3 as iio

    fig = iio.imread(out)
    assert fig.ndim == 3 and fig.shape[1] > 3 * 48                 # three panels and a colour bar
    with OpenEXR.File(str(exr), separate_channels=True) as f:
        ch = {name: c.pixels.astype(np.float64) for name, c in f.channels().items()}
    assert {"R", "G", "B", "raw.R", "raw.G", "raw.B", "diff.R", "diff.G", "diff.B"} <= set(ch)
    diff = np.stack([ch[c] - ch[f"raw.{c}"] for c in "RGB"], -1)
    assert np.allclose(diff, np.stack([ch[f"diff.{c}"] for c in "RGB"], -1), atol=1e-6)
    from btfdist.viz.render import geometry

    sphere = geometry("sphere", 48, (0, 0)).mask                 # the numbers are over the sphere's pixels
    rmse = float(np.sqrt(np.mean(diff[sphere] ** 2)))
    assert rmse == pytest.approx(info["rmse"], rel=1e-4)          # the numbers are the EXR's difference
    assert np.abs(diff).max() == pytest.approx(info["max"], rel=1e-4)


@pytest.mark.parametrize("suffix, magic", [(".gif", b"GIF8"), (".mp4", b"ftyp")])
def test_turntable(stores, tmp_path, suffix, magic):
    _, raw, comp = stores
    if suffix == ".mp4":
        pytest.importorskip("imageio_ffmpeg", reason="MP4 needs imageio-ffmpeg (the test extra installs it)")
    out = tmp_path / f"turn{suffix}"
    r = cli("render", comp, out, "--turntable", 6, "--size", 32, "--raw", raw)
    assert r.exit_code == 0, r.stderr
    assert magic in out.read_bytes()[:12]
    import imageio.v3 as iio

    frames = iio.imread(out, index=None) if suffix == ".gif" else iio.imread(out, plugin="FFMPEG", index=None)
    assert frames.shape[0] == 6 and frames.shape[2] >= 96           # compressed | raw | difference
    assert np.abs(frames[0].astype(int) - frames[3].astype(int)).mean() > 1   # the light moved


@pytest.mark.parametrize("args, pattern", [
    (["--light", "95,0"], r"--light.*theta 95 must lie in \[0, 90\]"),
    (["--light", "abc"], r"--light.*is not THETA,PHI"),
    (["--shape", "torus"], r"'torus' is not one of"),
    (["--rank", "99"], r"--rank.*99 is above the store's 12 components"),
    (["--turntable", "3"], r"the output must end in .gif or .mp4"),
    (["--mip", "5"], r"mip level 5 boxes 32 x 32 texels, which does not divide the texture's 16 x 16"),
])
def test_render_bad_input_is_one_line_and_writes_nothing(stores, tmp_path, args, pattern):
    _, _, comp = stores
    out = tmp_path / "x.png"
    r = cli("render", comp, out, *args)
    assert r.exit_code != 0
    assert_one_error_line(r.stderr, pattern)
    assert list(tmp_path.iterdir()) == []


def test_render_mip_level_is_the_box_filtered_store(stores, tmp_path):
    import imageio.v3 as iio

    from btfdist.io.compressed import open_compressed
    from btfdist.model.derive import mip
    from btfdist.viz.pictures import pixels
    from btfdist.viz.render import render

    _, _, comp = stores
    out = tmp_path / "far.png"
    r = cli("render", comp, out, "--mip", 2, "--size", 32, "--exposure", 6)
    assert r.exit_code == 0, r.stderr
    ref = pixels(render(mip(open_compressed(comp), 2), size=32).rgb(), 6.0)
    assert np.array_equal(iio.imread(out), ref)


def test_render_refuses_an_output_inside_the_store_and_a_missing_store(stores, tmp_path):
    folder, raw, comp = stores
    r = cli("render", comp, comp / "x.png")
    assert r.exit_code == 1 and not (comp / "x.png").exists()
    assert_one_error_line(r.stderr, r"inside|is, contains")
    r = cli("render", tmp_path / "none.zarr", tmp_path / "x.png")
    assert r.exit_code == 1
    assert_one_error_line(r.stderr, r"does not exist")


def test_render_to_a_full_disk_leaves_nothing(stores, tmp_path):
    _, _, comp = stores
    out = tmp_path / "big.png"
    r = subprocess.run(["bash", "-c", f"ulimit -f 16; exec {BIN} render {comp} {out} --size 512"],
                       capture_output=True, text=True, timeout=240)
    assert r.returncode != 0
    assert_one_error_line(r.stderr, r"File too large|No space|Errno 27")
    assert not out.exists() and [p.name for p in tmp_path.iterdir()] == []


def _start_viewer(*args):
    proc = subprocess.Popen([str(BIN), "view", *map(str, args), "--port", "0"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    line = proc.stdout.readline()
    m = re.search(r"serving (http://127\.0\.0\.1:\d+/)", line)
    if not m:
        proc.kill()
        raise AssertionError(f"no URL: {line!r} {proc.stderr.read()}")
    return proc, m.group(1)


def test_view_serves_the_page_the_factors_and_renders_on_localhost(stores):
    from btfdist.io.compressed import open_compressed
    from btfdist.model.sampling import sampler_for

    _, raw, comp = stores
    proc, url = _start_viewer(comp, "--raw", raw, "--size", 64)
    try:
        page = urllib.request.urlopen(url, timeout=60).read().decode()
        assert "viewer.js" in page and "http" not in page.replace("http-equiv", "")   # no external asset
        js = urllib.request.urlopen(url + "viewer.js", timeout=60).read().decode()
        assert "webgl2" in js and not re.search(r"https?://", js)
        meta = json.loads(urllib.request.urlopen(url + "meta.json", timeout=60).read())
        assert meta["rank"] == 12 and meta["ny"] == meta["nx"] == 16 and meta["has_raw"]
        sampler = sampler_for(open_compressed(comp))
        assert meta["light_mesh"]["cells"] == sampler.light_mesh.tables()["cells"]
        basis = np.frombuffer(urllib.request.urlopen(url + "data/basis.f32", timeout=60).read(), "<f4")
        G = meta["groups"]
        assert basis.size == meta["rows"] * 3 * G * 4
        packed = basis.reshape(meta["rows"], 3, G * 4)[..., :13]
        assert np.array_equal(packed, sampler._basis_host[0].astype(np.float32))
        png = urllib.request.urlopen(url + "render/raw.png?light=30,10&view=0,0&size=32&exposure=4", timeout=120).read()
        assert png.startswith(b"\x89PNG")
        with pytest.raises(urllib.error.HTTPError):
            urllib.request.urlopen(url + "data/../../etc/passwd", timeout=60)
    finally:
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and err.strip().splitlines()[-1] == "error: interrupted"
    assert "Traceback" not in err


def test_view_listens_only_on_localhost(stores):
    import socket

    _, _, comp = stores
    proc, url = _start_viewer(comp)
    try:
        port = int(url.rsplit(":", 1)[1].strip("/"))
        addrs = [a for a in {i[4][0] for i in socket.getaddrinfo(socket.gethostname(), None, socket.AF_INET)}
                 if not a.startswith("127.")]
        for addr in addrs:   # another interface of this machine: refused
            with pytest.raises(OSError):
                socket.create_connection((addr, port), timeout=5).close()
    finally:
        proc.terminate()
        proc.communicate(timeout=60)
    assert proc.returncode == 143


def test_view_of_a_missing_store_is_one_line(tmp_path):
    r = cli("view", tmp_path / "none.zarr", "--port", 0)
    assert r.exit_code == 1
    assert_one_error_line(r.stderr, r"does not exist")
