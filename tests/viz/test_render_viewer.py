"""The browser viewer in a real browser (issue 21): Debian's Chromium driven by Playwright (the system browser
through ``executable_path``, no download), started by the test against a real ``btfdist view`` process.

For each scene the page is set to a light, a view, a shape, a rank and an exposure, the canvas is taken as a
screenshot, and its pixels are compared with ``btfdist render`` at the same settings. The shader decodes in
float32 and the library in float32 with float64 weights, so values agree to ~1e-6 relative: a pixel may
round to the next 8-bit level, and a pixel whose centre lies within float32 rounding of the shape's outline
may be in one picture and not in the other. Tolerance: every pixel within 1 level, except at most 0.3 % of
them (the outline), and the mean difference below 0.05 levels.
"""

from __future__ import annotations

import io
import re
import shutil
import signal
import subprocess

import numpy as np
import pytest

from _helpers import BIN, run_cli

CHROMIUM = next((p for p in map(shutil.which, ("chromium", "chromium-browser")) if p), None)
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="no Chromium installed (Debian: apt-get install "
                                                         "chromium; .ci/run installs it)")
#: WebGL2 without a GPU: ANGLE on SwiftShader (Chromium refuses software WebGL unless told it may).
FLAGS = ["--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"]
SIZE = 96


@pytest.fixture(scope="module")
def browser():
    """One headless Chromium for the module (Playwright's sync API allows one running instance a thread)."""
    pytest.importorskip("playwright", reason="playwright is in the test extra: pip install -e '.[test]'")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        chromium = pw.chromium.launch(executable_path=CHROMIUM, args=FLAGS, headless=True)
        yield chromium
        chromium.close()


@pytest.fixture(scope="module")
def viewer(browser, tmp_path_factory):
    import btfdist
    from btfdist.runtime.client import make_client

    folder = tmp_path_factory.mktemp("viewer")
    raw = folder / "raw.zarr"
    r = run_cli("synth", raw, "--size", 16, "--material", "mosaic")
    assert r.returncode == 0, r.stderr
    client = make_client(workers=1, threads_per_worker=2, dashboard=False)
    try:
        btfdist.compress(raw, folder / "c.zarr", k=12, client=client)
    finally:
        client.close()
    comp = folder / "c.zarr"
    proc = subprocess.Popen([str(BIN), "view", str(comp), "--port", "0", "--size", str(SIZE)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    line = proc.stdout.readline()
    url = re.search(r"http://127\.0\.0\.1:\d+/", line)
    assert url, (line, proc.stderr.read() if proc.poll() is not None else "")
    errors = []
    page = browser.new_page(viewport={"width": 900, "height": 700}, device_scale_factor=1)
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(url.group(0))
    page.evaluate("window.btfViewer.ready")
    yield page, comp, folder, errors
    page.close()
    proc.send_signal(signal.SIGINT)
    proc.communicate(timeout=60)


def _canvas(page) -> np.ndarray:
    import imageio.v3 as iio

    box = page.locator("#view").bounding_box()
    shot = page.screenshot(clip={"x": round(box["x"]), "y": round(box["y"]), "width": SIZE, "height": SIZE})
    return iio.imread(io.BytesIO(shot))[..., :3]


SCENES = [   # shape, light, view, rank (None: all), exposure
    ("sphere", (45, 30), (0, 0), None, 6.0),
    ("sphere", (70, -120), (35, 60), 4, 6.0),        # grazing light, oblique view, a rank prefix
    ("plane", (30, 200), (40, -30), None, 5.0),
    ("cylinder", (60, 10), (20, 100), 0, 8.0),        # rank 0: the mean alone
]


@pytest.mark.parametrize("shape, light, view, rank, exposure", SCENES)
def test_screenshot_matches_btfdist_render(viewer, tmp_path, shape, light, view, rank, exposure):
    import imageio.v3 as iio

    page, comp, _, errors = viewer
    state = {"shape": shape, "light": list(light), "view": list(view), "exposure": exposure, "size": SIZE}
    if rank is not None:
        state["rank"] = rank
    else:
        state["rank"] = 12
    page.evaluate("s => window.btfViewer.set(s)", state)
    shot = _canvas(page)
    out = tmp_path / "lib.png"
    args = ["render", comp, out, "--shape", shape, "--size", SIZE, "--light", f"{light[0]},{light[1]}",
            "--view", f"{view[0]},{view[1]}", "--exposure", exposure]
    if rank is not None:
        args += ["--rank", rank]
    r = run_cli(*args)
    assert r.returncode == 0, r.stderr
    lib = iio.imread(out)
    diff = np.abs(shot.astype(int) - lib.astype(int)).max(axis=-1)
    assert lib.max() > 50 and (lib.sum(-1) > 0).mean() > 0.2            # a picture, not a black square
    assert (diff > 1).mean() <= 0.003, f"{(diff > 1).sum()} pixels differ by more than 1 level (max {diff.max()})"
    assert diff.mean() < 0.05
    assert errors == []


def test_dragging_moves_the_light(viewer):
    page, _, _, errors = viewer
    page.evaluate("s => window.btfViewer.set(s)", {"shape": "sphere", "light": [30, 0], "view": [0, 0], "rank": 12,
                                                     "exposure": 6.0, "size": SIZE})
    before = _canvas(page)
    box = page.locator("#view").bounding_box()
    page.mouse.move(box["x"] + 40, box["y"] + 40)
    page.mouse.down()
    page.mouse.move(box["x"] + 80, box["y"] + 60, steps=4)
    page.mouse.up()
    light = page.evaluate("window.btfViewer.viewer.state.light")
    assert light[1] == pytest.approx(20.0) and light[0] == pytest.approx(36.0)   # 0.5 deg/px in phi, 0.3 in theta
    assert np.abs(_canvas(page).astype(int) - before.astype(int)).mean() > 1
    assert errors == []


def _factor_store(kind, path):
    """A LocalPCA or per-channel store of random factors (16 x 16 texels, UBO2003), written as btfdist writes."""
    from btfdist.io.compressed import write_compressed
    from btfdist.model.compressed import build_compressed
    from btfdist.model.directions import UBO2003
    from btfdist.model.layout import make_dataset
    from btfdist.model.localpca import localpca_dataset
    from btfdist.model.percolor import per_channel_dataset

    rng = np.random.default_rng(21)
    n = len(UBO2003)
    ny = nx = 16
    attrs = {"raw_attrs": {"cosine_in_data": True}}

    def raw(channels):
        return make_dataset(np.zeros((n, n, len(channels), ny, nx), np.float32), UBO2003.theta, UBO2003.phi,
                            UBO2003.theta, UBO2003.phi, channels)

    if kind == "localpca":
        m, c, L = n * n * 3, 4, 3
        bases = np.stack([np.linalg.qr(rng.standard_normal((m, c)))[0] for _ in range(L)])
        means = rng.uniform(0.05, 0.15, (L, m))
        labels = (np.arange(ny)[:, None] // 6 + np.arange(nx)[None, :] // 6) % L
        ds = localpca_dataset(raw(["R", "G", "B"]), means, bases * 0.3, rng.uniform(1, 2, (L, c)),
                              np.bincount(labels.ravel(), minlength=L), rng.standard_normal((ny, nx, c)) * 0.1,
                              labels, means.mean(0), (n, n, 3), np.float32, attrs)
    else:
        parts = {}
        for name, k, level in (("Y", 4, 0.1), ("Co", 2, 0.0), ("Cg", 1, 0.0)):
            U = np.linalg.qr(rng.standard_normal((n * n, k)))[0]
            V = np.linalg.qr(rng.standard_normal((ny * nx, k)))[0].reshape(ny, nx, k)
            parts[name] = build_compressed(raw([name]), U, np.linspace(3, 1, k), V, np.full(n * n, level),
                                           np.float32, {})
        ds = per_channel_dataset(parts, "ycocg", attrs)
    return write_compressed(ds, path)


@pytest.mark.parametrize("kind", ["localpca", "per-channel"])
def test_other_kinds_in_the_viewer_match_btfdist_render(kind, browser, tmp_path):
    import imageio.v3 as iio

    store = _factor_store(kind, tmp_path / f"{kind}.zarr")
    proc = subprocess.Popen([str(BIN), "view", str(store), "--port", "0", "--size", str(SIZE), "--exposure", "4"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        url = re.search(r"http://127\.0\.0\.1:\d+/", proc.stdout.readline())
        assert url, proc.stderr.read() if proc.poll() is not None else "no URL"
        page = browser.new_page(viewport={"width": 900, "height": 700}, device_scale_factor=1)
        errors = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(url.group(0))
        page.evaluate("window.btfViewer.ready")
        page.evaluate("s => window.btfViewer.set(s)", {"shape": "sphere", "light": [40, 60], "view": [25, 10],
                                                         "exposure": 4.0, "size": SIZE})
        shot = _canvas(page)
        page.close()
    finally:
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=60)
    out = tmp_path / "lib.png"
    r = run_cli("render", store, out, "--size", SIZE, "--light", "40,60", "--view", "25,10", "--exposure", 4)
    assert r.returncode == 0, r.stderr
    lib = iio.imread(out)
    diff = np.abs(shot.astype(int) - lib.astype(int)).max(axis=-1)
    assert lib.max() > 50 and errors == []
    assert (diff > 1).mean() <= 0.003, f"{(diff > 1).sum()} pixels differ by more than 1 level (max {diff.max()})"
