"""``btfdist demo``: synthesize a small BTF, compress it on a LocalCluster with NumPy, evaluate, render, report."""

from __future__ import annotations

import time
from pathlib import Path

import click

from .group import main


def run_demo(workdir="btfdist-demo", *, material: str = "brick", size: int = 32, sampling: str = "ubo2003",
             k: int = 16, workers: int | None = None, seed: int = 0, echo=print) -> dict:
    """Run the whole pipeline once on built-in synthetic data and return (and print) a short summary.

    Writes ``raw.zarr`` and ``compressed.zarr`` under ``workdir`` (replacing earlier demo stores there), on a
    LocalCluster started for the run and closed after it, and ``render.png``: the compressed BTF on a sphere
    under an unmeasured light beside the raw one and their difference (``btfdist render --raw``).

    Parameters
    ----------
    workdir : str or path-like
        Folder of the two stores (created if missing).
    material : str
        Synthetic material (:data:`btfdist.synth.materials.MATERIALS`).
    size : int
        Texels along each side of the square texture.
    sampling : str
        Direction sampling, ``"ubo2003"`` or ``"ubo2014"``.
    k : int
        Components kept.
    workers : int, optional
        LocalCluster workers; default sized to the machine.
    seed : int
        Seed of the synthetic data.
    echo : callable
        Called with each line of the summary (and the dashboard link).

    Returns
    -------
    dict
        ``material``, ``sampling``, ``matrix`` ("m x n"), ``raw_mb`` (float32 MB), ``k``, ``synth_s`` and
        ``compress_s`` (seconds), ``abrdf_rmse``, ``relative_frobenius_error``, ``psnr_db`` (None when
        exact), ``compression_ratio`` (raw values over stored values), ``render_rmse`` (linear radiance, over the
        sphere's pixels), ``raw``, ``compressed`` and ``render`` (paths).
    """
    from ..api import compress, evaluate
    from ..synth.materials import write_synthetic
    from ..runtime.client import dashboard_link, make_client

    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    raw, out = workdir / "raw.zarr", workdir / "compressed.zarr"
    t0 = time.perf_counter()
    write_synthetic(raw, material, size, sampling, seed, overwrite=True)
    t_synth = time.perf_counter() - t0
    client = make_client(workers=workers)
    try:
        link = dashboard_link(client)
        if link:
            echo(f"dashboard: {link}")
        t1 = time.perf_counter()
        ds = compress(raw, out, k=k, client=client, overwrite=True, progress=True)
        t_compress = time.perf_counter() - t1
        report = evaluate(raw, out, client=client)
    finally:
        cluster = client.cluster
        client.close()
        if cluster is not None:
            cluster.close()
    from ..io.stores import open_btf
    from ..viz.pictures import comparison_figure, default_exposure
    from ..viz.render import render

    t2 = time.perf_counter()
    light, view = (50.0, 20.0), (20.0, -30.0)    # a light between the sampled ones
    shaded = render(ds, shape="sphere", size=256, light=light, view=view)
    reference = render(open_btf(raw), shape="sphere", size=256, light=light, view=view)
    picture = workdir / "render.png"
    stats = comparison_figure(picture, shaded.rgb(), reference.rgb(), reference.mask, default_exposure(reference.rgb()),
                              f"{material} on a sphere, light {light}, view {view}, k = {k}", [raw, out])
    t_render = time.perf_counter() - t2
    n_view, n_light, n_channel = ds["U"].shape[:3]
    ny, nx = ds["V"].shape[:2]
    m, n = n_view * n_light * n_channel, ny * nx
    raw_values = m * n
    stored_values = m * k + k + n * k + m
    summary = {
        "material": material, "sampling": sampling, "matrix": f"{m} x {n}", "raw_mb": raw_values * 4 / 1e6,
        "k": k, "synth_s": t_synth, "compress_s": t_compress, "abrdf_rmse": report["abrdf_rmse"],
        "relative_frobenius_error": report["relative_frobenius_error"], "psnr_db": report["psnr_db"],
        "compression_ratio": raw_values / stored_values, "render_rmse": stats["rmse"], "raw": str(raw),
        "compressed": str(out), "render": str(picture),
    }
    rows = [
        ("BTF", f"{material}, {size}x{size} texels, {sampling} ({n_view} views x {n_light} lights x {n_channel})"),
        ("matrix", f"{summary['matrix']} float32 ({summary['raw_mb']:.1f} MB)"),
        ("k", str(k)),
        ("synthesize", f"{t_synth:.1f} s"),
        ("compress", f"{t_compress:.1f} s (2 passes over the data)"),
        ("ABRDF RMSE", f"{report['abrdf_rmse']:.4g}"),
        ("relative Frobenius error", f"{report['relative_frobenius_error']:.4g}"),
        ("PSNR", "infinite (exact)" if report["psnr_db"] is None else f"{report['psnr_db']:.1f} dB"),
        ("compression ratio", f"{summary['compression_ratio']:.1f} : 1"),
        ("render", f"{picture} (sphere, compressed | raw | difference; RMSE {stats['rmse']:.3g} = "
                   f"{100 * stats['relative_rmse']:.2f} % of the raw RMS, {t_render:.1f} s)"),
        ("raw store", str(raw)),
        ("compressed store", str(out)),
    ]
    width = max(len(r[0]) for r in rows)
    for name, value in rows:
        echo(f"{name:<{width}}  {value}")
    return summary


@main.command()
@click.option("--dir", "workdir", type=click.Path(file_okay=False), default="btfdist-demo", show_default=True,
              help="Where the demo's stores go.")
@click.option("--material", type=click.Choice(["brick", "grass", "gravel"]), default="brick", show_default=True)
@click.option("--size", type=click.IntRange(min=4), default=32, show_default=True, help="Texels along y and x.")
@click.option("--sampling", type=click.Choice(["ubo2003", "ubo2014"]), default="ubo2003", show_default=True)
@click.option("-k", "--components", "k", type=click.IntRange(min=1), default=16, show_default=True)
@click.option("--workers", type=click.IntRange(min=1), default=None, help="LocalCluster workers.")
def demo(workdir, material, size, sampling, k, workers):
    """Synthesize a small BTF, compress it on a LocalCluster with NumPy, evaluate and render it, print a summary."""
    run_demo(workdir, material=material, size=size, sampling=sampling, k=k, workers=workers, echo=click.echo)
