"""The commands that run on a cluster: ``btfdist compress`` and ``btfdist evaluate``.

Every ``compress`` option is generated from :data:`btfdist.config.OPTIONS` (:mod:`btfdist.cli.options`) and passed to
:func:`btfdist.api.check_compress_inputs` as given (None: not given), which resolves and checks them all
before a cluster starts; the command checks nothing itself.
"""

from __future__ import annotations

import click

from ..options import PRESETS
from .group import _apply, close, cluster_options, job_paths, main, start_client
from .options import MethodName, option

# The compress section's keys, in --help order, with their flags where they are not --KEY.
_COMPRESS_OPTIONS = [
    option("compress", "k", "-k", "--components"),
    option("compress", "preset", type=click.Choice(list(PRESETS))),
    option("compress", "iters"),
    option("compress", "tol"),
    option("compress", "oversample"),
    option("compress", "solver"),
    option("compress", "v", "--v"),
    option("compress", "keep"),
    option("compress", "merge"),
    option("compress", "block-cols"),
    option("compress", "split-every"),
    option("compress", "seed"),
    option("compress", "dtype"),
    option("compress", "tf32"),
    option("compress", "keep-blocks"),
    option("compress", "reader"),
    option("compress", "target-rmse", metavar="X"),
    option("compress", "energy", metavar="F"),
    option("compress", "texels", metavar="Y0:Y1,X0:X1"),
    option("compress", "views", metavar="LIST"),
    option("compress", "lights", metavar="LIST"),
    option("compress", "color"),
    option("compress", "chroma-k"),
    option("compress", "overwrite"),
    option("compress", "resume"),
    option("compress", "checkpoint", negatable=True),
    click.option("--json", "as_json", is_flag=True, help="Print the run's summary as JSON."),
    option("compress", "method", type=MethodName()),
    option("compress", "clusters"),
    option("compress", "cluster-k"),
    option("compress", "cluster-iters"),
]


@main.command()
@click.argument("raw", type=click.Path(), required=False)
@click.argument("out", type=click.Path(file_okay=False), required=False)
@(lambda func: _apply(_COMPRESS_OPTIONS, func))
@cluster_options
def compress(raw, out, as_json, config_file, verbose, workers, threads_per_worker, local_workers, private,
             memory_limit, scheduler, scheduler_file, gpu, timeout, dashboard, **options):
    """Compress the raw BTF store RAW into the Zarr store OUT (two passes over RAW; one with --v one-pass).

    With --config FILE, RAW and OUT may come from the file's job section (job.input, job.output), as
    jobs/compress.py runs it.
    """
    from ..io.chunks import stored_nbytes

    raw, out = job_paths(raw, out, config_file)
    cluster = dict(workers=workers, threads_per_worker=threads_per_worker, local_workers=local_workers,
                   private=private, memory_limit=memory_limit, scheduler=scheduler, scheduler_file=scheduler_file, gpu=gpu,
                   timeout=timeout, dashboard=dashboard)
    size = stored_nbytes(raw)   # from the store's metadata: the cluster's shape is known before it is opened

    def check():
        from ..api import check_compress_inputs

        return check_compress_inputs(raw, out, config_file=config_file, **options)

    if size is None:   # no store there: the check fails, with no cluster started
        plan = check()
        client, progress = start_client(config_file, verbose, data_bytes=plan.data_bytes, **cluster)
    else:   # the cluster starts while the input is opened and checked; a bad input still stops it
        client, progress, plan = start_client(config_file, verbose, data_bytes=size, meanwhile=check, **cluster)
    try:
        ds = plan.run(client, progress=progress)
    finally:
        close(client)
    warning = ds.attrs.get("rank_selection", {}).get("warning")
    if warning:   # the run's own warnings went to its log file
        click.echo(f"warning: {warning}", err=True)
    click.echo(plan.method.summary(ds, out, as_json))


@main.command()
@click.argument("raw", type=click.Path())
@click.argument("compressed", type=click.Path())
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON.")
@click.option("--plots", "plots", type=click.Path(file_okay=False), default=None, metavar="DIR",
              help="Write spectrum, error-against-rank, per-texel and per-direction error PNGs into DIR "
                   "(and report the ABRDF RMSE of every prefix of the components).")
@cluster_options
def evaluate(raw, compressed, as_json, plots, config_file, verbose, **cluster):
    """Error report of COMPRESSED against RAW: ABRDF RMSE, relative Frobenius error, PSNR, captured energy."""
    import json

    from ..config import resolve
    from ..methods import registered
    from ..pipeline.evaluate import prepare_evaluate

    from ..io.chunks import stored_nbytes

    job = prepare_evaluate(raw, compressed, plots=plots, methods=registered())   # before a cluster starts
    client, progress = start_client(config_file, verbose, data_bytes=stored_nbytes(raw), **cluster)
    try:
        report = job.run(client, progress=progress,
                         pause_timeout=resolve("cluster", config_file=config_file)["pause-timeout"])
    finally:
        close(client)
    if as_json:
        click.echo(json.dumps(report, indent=2, allow_nan=False))
        return
    for key in ("abrdf_rmse", "relative_frobenius_error", "psnr_db", "captured_energy", "n_components",
                "n_rows", "n_columns", "n_blocks", "seconds"):
        value = "infinite (exact)" if key == "psnr_db" and report[key] is None else report[key]
        click.echo(f"{key:<26} {value:.6g}" if isinstance(value, float) else f"{key:<26} {value}")
    for path in report.get("plots", []):
        click.echo(f"wrote {path}")
