"""Writes worked_example.ipynb (outputs stripped) from the cells below: edit here, run
`python notebooks/make_worked_example.py`, commit both. tests/test_notebooks.py executes the notebook."""

from pathlib import Path

import nbformat
from nbformat.v4 import new_notebook, new_markdown_cell, new_code_cell

cells = []
md = lambda s: cells.append(new_markdown_cell(s.strip()))
code = lambda s: cells.append(new_code_cell(s.strip()))

md("""
# A worked example: model only what a scene requires

This notebook synthesizes a small BTF, compresses it on a Dask `LocalCluster`, evaluates it (with figures),
picks a rank by a target error, plots the trade between storage and error and renders the material. It runs in about a minute on
a laptop; the test suite executes it end to end (`tests/test_notebooks.py`).

Change `SIZE`, `SAMPLING` and `K` below for a larger example.
""")
code("""
import os
import tempfile
from pathlib import Path

import numpy as np
from distributed import Client, LocalCluster
from IPython.display import Image, display
from matplotlib.figure import Figure

import btfdist
from btfdist.btf import write_synthetic
from btfdist.model.percolor import storage_values

SIZE = int(os.environ.get("WORKED_EXAMPLE_SIZE", 16))   # texels per side
SAMPLING = "ubo2003"                                       # 81 views x 81 lights
K = 16                                                     # the most components we are willing to store
WORKDIR = Path(os.environ.get("WORKED_EXAMPLE_DIR") or tempfile.mkdtemp(prefix="btfdist-notebook-"))
print("working in", WORKDIR)
""")
md("""
## 1. Synthesize a BTF

A rendered brick surface (scikit-image's photograph as albedo, mesoscale shadowing and masking) with 1 %
multiplicative sensor noise, written to a Zarr store in tiles of texels that hold every direction.
""")
code("""
raw = write_synthetic(WORKDIR / "raw.zarr", "brick", SIZE, SAMPLING, 0, noise=0.01, overwrite=True)
ds = btfdist.open_btf(raw)
print(ds["btf"].shape, ds["btf"].dtype, f"{ds['btf'].nbytes / 1e6:.1f} MB")
""")
md("""
## 2. Compress on a LocalCluster

One worker process with two threads. The output's attrs hold the parameters, the timings and the error
report, which includes the ABRDF RMSE of every prefix of the components: a renderer that loads only the
first k' components knows its error without measuring again.
""")
code("""
cluster = LocalCluster(n_workers=1, threads_per_worker=2, dashboard_address=":0")
client = Client(cluster)
out = btfdist.compress(raw, WORKDIR / "k16.zarr", k=K, client=client, overwrite=True)
report = out.attrs["error_report"]
print(f"k = {out.sizes['component']}: ABRDF RMSE {report['abrdf_rmse']:.5f}, "
      f"captured energy {report['captured_energy']:.4f}")
prefix = np.array(report["abrdf_rmse_prefix"])
print("ABRDF RMSE of the first k' components:", np.round(prefix, 5))
""")
md("""
## 3. Evaluate, with figures

`evaluate` reads the raw data once more and measures the reconstruction block by block; with `plots=` it
also writes four PNG files: the singular value spectrum, the error against rank, a per-texel error map and
the error per view and light.
""")
code("""
evaluation = btfdist.evaluate(raw, WORKDIR / "k16.zarr", client=client, plots=WORKDIR / "plots")
print(f"evaluate: ABRDF RMSE {evaluation['abrdf_rmse']:.5f} (compress reported {report['abrdf_rmse']:.5f})")
assert np.allclose(evaluation["abrdf_rmse_prefix"], prefix, rtol=1e-4)
for path in evaluation["plots"]:
    display(Image(filename=path, width=520))
""")
md("""
## 4. Pick a rank by a target

Ask for an ABRDF RMSE instead of a rank: pass 1 estimates the rank from its spectrum, pass 2 projects a few
components more and verifies every prefix exactly; the output holds the smallest rank that meets the target
(or says by how much it missed).
""")
code("""
target = float(prefix[K // 2])          # an error that about K/2 components reach
chosen = btfdist.compress(raw, WORKDIR / "target.zarr", k=K, target_rmse=target, client=client, overwrite=True)
selection = chosen.attrs["rank_selection"]
print(f"target ABRDF RMSE {target:.5f}: estimated k = {selection['k_estimate']}, projected "
      f"{selection['k_projected']}, delivered k = {selection['k']} "
      f"(ABRDF RMSE {selection['achieved']:.5f}, met: {selection['met']})")
assert selection["met"] and selection["achieved"] <= target
""")
md("""
## 5. Per-channel ranks after a colour decorrelation

Chroma varies less than luma across directions: YCoCg with fewer components for Co and Cg than for Y, against
a joint RGB factorization of about the same storage, both measured in RGB.
""")
code("""
ycocg = btfdist.compress(raw, WORKDIR / "ycocg.zarr", k=K, color="ycocg", chroma_k=K // 4, client=client,
                         overwrite=True)
ycocg_error = btfdist.evaluate(raw, WORKDIR / "ycocg.zarr", client=client)["abrdf_rmse"]
m, n = evaluation["n_rows"], evaluation["n_columns"]
k_rgb = max(1, (storage_values(ycocg) - m) // (m + n + 1))   # joint RGB stores k (m + n + 1) + m values
print(f"YCoCg ranks {ycocg.attrs['channel_ranks']}: {storage_values(ycocg)} values, ABRDF RMSE {ycocg_error:.5f}")
print(f"RGB joint k = {k_rgb}: {k_rgb * (m + n + 1) + m} values, ABRDF RMSE {prefix[k_rgb]:.5f}")
""")
md("""
## 6. The trade: storage against error

Every prefix of the k = 16 model is a model of its own; its storage is k' (m + n + 1) + m numbers.
""")
code("""
ks = np.arange(len(prefix))
storage = ks * (m + n + 1) + m
fig = Figure(figsize=(6.4, 4.2), dpi=100)
ax = fig.add_subplot()
ax.semilogy(storage / 1e3, prefix, "o-", ms=3, label="RGB joint, prefixes k' = 0..16")
ax.semilogy([storage_values(ycocg) / 1e3], [ycocg_error], "s", color="C3", label=f"YCoCg, ranks {ycocg.attrs['channel_ranks']}")
ax.axhline(target, color="0.5", lw=0.8, ls="--", label=f"target {target:.4f}: k = {selection['k']}")
ax.set_xlabel("stored values (thousands)")
ax.set_ylabel("ABRDF RMSE")
ax.grid(True, which="both", alpha=0.3)
ax.legend(fontsize=8)
ax.set_title(f"storage against error, brick {SIZE}x{SIZE}, {SAMPLING}")
fig.tight_layout()
fig.savefig(WORKDIR / "trade.png")
display(Image(filename=str(WORKDIR / "trade.png"), width=520))
""")
md("""
## 7. Look at the material: render it

A compressed BTF exists to be rendered. `btfdist.decode` answers queries anywhere: a texture point and a
light and a view direction, interpolated bilinearly over 4 texels and barycentrically over 3 sampled views
and 3 sampled lights (a Delaunay triangulation of each direction set in parabolic coordinates). Below, the
k = 16 model on a sphere under a light that was never measured (theta 50, phi 20: between the samples),
beside the raw BTF rendered the same way, and their difference with its colour scale. `btfdist render
k16.zarr out.png --raw raw.zarr` draws the same figure from the command line; `btfdist view k16.zarr` opens a
relighting viewer in the browser.
""")
code("""
from btfdist.io.compressed import open_compressed
from btfdist.viz.pictures import comparison_figure, default_exposure
from btfdist.viz.render import render

light, view = (50.0, 20.0), (20.0, -30.0)
print("decode at one point:", btfdist.decode(WORKDIR / "k16.zarr", [0.3, 0.7], [0.6, 0.3, 0.742], [0, 0, 1.0]))
compressed = render(open_compressed(WORKDIR / "k16.zarr"), shape="sphere", size=256,
                    light=light, view=view)
reference = render(btfdist.open_btf(raw), shape="sphere", size=256, light=light, view=view)
stats = comparison_figure(WORKDIR / "render.png", compressed.rgb(), reference.rgb(), reference.mask,
                          default_exposure(reference.rgb()), f"sphere, light {light}, view {view}, k = {K}")
print(f"rendered: RMSE {stats['rmse']:.4g} ({100 * stats['relative_rmse']:.2f} % of the raw RMS), max {stats['max']:.4g}")
display(Image(filename=str(WORKDIR / "render.png"), width=780))
""")
code("""
client.close()
cluster.close()
""")
nb = new_notebook(cells=cells, metadata={"kernelspec": {"name": "python3", "display_name": "Python 3", "language": "python"},
                                         "language_info": {"name": "python"}})
nbformat.write(nb, Path(__file__).with_name("worked_example.ipynb"))
