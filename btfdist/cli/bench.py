"""``btfdist bench``: benchmarks that are features (the trade-off sweep)."""

from __future__ import annotations

from pathlib import Path

import click

from .group import main


@main.group()
def bench():
    """Benchmarks that are features: sweeps whose tables choose the defaults."""


@bench.command("tradeoff")
@click.option("--config", "config_file", type=click.Path(dir_okay=False, exists=True), default=None,
              help="YAML sweep definition [configs/tradeoff.yaml of the source tree; outside one, give --config].")
@click.option("--out", "out_prefix", type=click.Path(dir_okay=False), default="tradeoff", show_default=True,
              help="Output prefix: writes PREFIX.json, PREFIX.md and PREFIX.png.")
@click.option("--backend", type=click.Choice(["numpy", "cupy"]), default="numpy", show_default=True,
              help="Where block_pca runs (cupy: the GPU, float32 and TF32).")
@click.option("--overwrite", is_flag=True, help="Replace existing output files.")
def bench_tradeoff(config_file, out_prefix, backend, overwrite):
    """Sweep the numerical knobs (iterations, tolerance, oversampling, solver, keep, blocks, merge, dtype,
    V in one pass) against scikit-learn randomized_svd and dask svd_compressed; table, JSON and Pareto plot."""
    import shlex
    import sys

    from ..bench.tradeoff import default_config_path, load_config, run_sweep

    prefix = Path(out_prefix)
    existing = [str(prefix.with_suffix(x)) for x in (".json", ".md", ".png") if prefix.with_suffix(x).exists()]
    if existing and not overwrite:
        raise click.UsageError(f"{existing[0]} exists; pass --overwrite to replace it")
    config = load_config(config_file or default_config_path())
    result = run_sweep(config, prefix, backend=backend, command=" ".join(shlex.quote(a) for a in
                       ["btfdist", *sys.argv[1:]]), log=lambda line: click.echo(line, err=True))
    d = result["default_row"]
    click.echo(f"wrote {prefix}.json, .md, .png: {len(result['summary'])} settings on {len(result['cases'])} cases; "
               f"default {result['default']}: {d['seconds']:.3f} s, mean excess {d['mean_excess_percent']:.3g} %, "
               f"Pareto front: {d['pareto']}, within 5 %: {d['within_5_percent']}")
