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
def viewer(tmp_path_factory):
    pytest.importorskip("playwright", reason="playwright is in the test extra: pip install -e '.[test]'")
    from playwright.sync_api import sync_playwright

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
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=FLAGS, headless=True)
        page = browser.new_page(viewport={"width": 900, "height": 700}, device_scale_factor=1)
        page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(url.group(0))
        page.evaluate("window.btfViewer.ready")
        yield page, comp, folder, errors
        browser.close()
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
