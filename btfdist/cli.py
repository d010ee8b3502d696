"""``btfdist`` command line: a thin click layer over the library.

Contract: ``--help`` on every command; exit 0 on success; bad input exits non-zero with one line
``error: ...`` on stderr and no traceback. SIGINT (Ctrl-C) and SIGTERM stop a command the same way, after
its temporaries are removed: one line ``error: interrupted`` (exit 130) or ``error: interrupted (SIGTERM)``
(exit 143 = 128 + 15).
"""

from __future__ import annotations

import contextlib
import functools
import signal
import sys
import threading
import warnings
from pathlib import Path

import click

# Errors that mean "bad input" (a missing file, an invalid store, a bad option value); anything else is a bug
# and keeps its traceback.
_INPUT_ERRORS = (ValueError, OSError, IndexError)

# The log of the cluster run in progress (btfdist.cluster.RunLog), so that an error line can name it.
_RUN_LOG = None


def _log_hint() -> str:
    return _RUN_LOG.hint() if _RUN_LOG is not None else ""


class _Terminated(KeyboardInterrupt):
    """SIGTERM, raised like Ctrl-C so that the same cleanup runs."""


def _on_sigterm(signum, frame):
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # a second SIGTERM ends the process at once
    raise _Terminated()


def _interrupted(err: KeyboardInterrupt):
    if isinstance(err, _Terminated):
        click.echo("error: interrupted (SIGTERM)", err=True)
        sys.exit(128 + signal.SIGTERM)
    click.echo("error: interrupted", err=True)
    sys.exit(128 + signal.SIGINT)


def _show_warning(message, category, filename, lineno, file=None, line=None, *, default):
    from .btf.output import LeftoverWarning
    from .scene import TargetWarning

    if issubclass(category, (LeftoverWarning, TargetWarning)):  # a note for the user, not a developer: one line
        click.echo(f"warning: {message}", err=True)
    else:
        default(message, category, filename, lineno, file, line)


class _Group(click.Group):
    """A click group that reports every usage or input error as a single ``error: ...`` line."""

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):
        global _RUN_LOG
        _RUN_LOG = None
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        main_thread = threading.current_thread() is threading.main_thread()  # signal handlers live there
        previous = signal.signal(signal.SIGTERM, _on_sigterm) if main_thread else None
        try:
            with warnings.catch_warnings():
                warnings.showwarning = functools.partial(_show_warning, default=warnings.showwarning)
                rv = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except KeyboardInterrupt as err:  # raised outside click's own handling
            _interrupted(err)
        except click.exceptions.Exit as stop:
            sys.exit(stop.exit_code)
        except click.ClickException as err:
            message = " ".join(err.format_message().split())
            hint = ""
            ctx = getattr(err, "ctx", None)
            if isinstance(err, click.UsageError) and ctx is not None:
                hint = f" (see '{ctx.command_path} --help')"
            click.echo(f"error: {message}{hint}", err=True)
            sys.exit(err.exit_code)
        except click.exceptions.Abort as err:
            if isinstance(err.__cause__, KeyboardInterrupt):  # click turns Ctrl-C into Abort
                _interrupted(err.__cause__)
            click.echo("error: aborted", err=True)
            sys.exit(1)
        except _INPUT_ERRORS as err:
            click.echo(f"error: {' '.join(str(err).split())}{_log_hint()}", err=True)
            sys.exit(1)
        finally:
            if main_thread:
                signal.signal(signal.SIGTERM, signal.SIG_DFL if previous is None else previous)
        # --help and friends return an exit code; commands return None on success.
        sys.exit(rv if isinstance(rv, int) else 0)


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="btfdist")
def main():
    """btfdist: distributed block PCA compression of Bidirectional Texture Functions."""


@main.command()
@click.argument("out", type=click.Path(dir_okay=True, file_okay=False))
# The choices repeat btfdist.btf.synth.MATERIALS (a test keeps them equal) so that --help need not import
# scikit-image.
@click.option("--material", type=click.Choice(["brick", "grass", "gravel", "lambert", "mosaic"]), default="brick",
              show_default=True, help="Surface: a texture photograph shipped by scikit-image, or a test material.")
@click.option("--size", type=click.IntRange(min=1), default=64, show_default=True, help="Texels along y and x.")
@click.option("--sampling", type=click.Choice(["ubo2003", "ubo2014"]), default="ubo2003", show_default=True,
              help="View and light direction set (81 or 151 directions).")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True,
              help="Seeds the colour palette, the window into the photograph and the noise.")
@click.option("--noise", type=click.FloatRange(min=0.0), default=0.0, show_default=True,
              help="Relative standard deviation of multiplicative sensor noise.")
@click.option("--shadows/--no-shadows", default=True, show_default=True, help="Mesoscale self-shadowing.")
@click.option("--masking/--no-masking", default=True, show_default=True, help="Mesoscale masking.")
@click.option("--parallax/--no-parallax", default=True, show_default=True, help="Parallax offset of the lookup.")
@click.option("--float16", "half", is_flag=True, help="Store float16 on disk (default float32).")
@click.option("--compressor", type=click.Choice(["none", "zstd"]), default="none", show_default=True,
              help="Chunk compression on disk.")
@click.option("--lowrank", "rank", type=click.IntRange(min=1), default=None, metavar="RANK",
              help="Instead of rendering: low-rank (RANK) plus --noise Gaussian noise, made on the GPU where "
                   "there is one and written by many threads (benchmark stores of tens of GB).")
@click.option("--directions", type=click.IntRange(min=1), default=95, show_default=True,
              help="With --lowrank: views and lights each (spiral directions).")
@click.option("--overwrite", is_flag=True, help="Replace an existing store at OUT.")
def synth(out, material, size, sampling, seed, noise, shadows, masking, parallax, half, compressor, rank,
          directions, overwrite):
    """Write a synthetic BTF to the Zarr store OUT (rendered chunk by chunk, flat memory)."""
    dtype = "float16" if half else None
    if rank is not None:
        from .btf.lowrank import write_lowrank

        path = write_lowrank(out, size=size, directions=directions, rank=rank, noise=noise, seed=seed,
                             dtype=dtype or "float32", compressor=compressor, overwrite=overwrite)
    else:
        from .btf.synth import write_synthetic

        path = write_synthetic(out, material, size, sampling, seed, noise=noise, shadows=shadows, masking=masking,
                               parallax=parallax, dtype=dtype, compressor=compressor, overwrite=overwrite)
    click.echo(f"wrote {path}")


@main.command()
@click.argument("raw", type=click.Path())
@click.argument("out_png", type=click.Path(dir_okay=False))
@click.option("--max-texels", type=click.IntRange(min=8), default=256, show_default=True,
              help="Decimate images to at most this many texels per side.")
@click.option("--exposure", type=click.FloatRange(min=0.0, min_open=True), default=None,
              help="Linear scale before sRGB encoding (default: from the data).")
def show(raw, out_png, max_texels, exposure):
    """Write a contact sheet of the raw BTF store RAW (view/light pairs and direction sets) to OUT_PNG."""
    from .btf.show import contact_sheet

    path = contact_sheet(raw, out_png, max_texels=max_texels, exposure=exposure)
    click.echo(f"wrote {path}")


def cluster_options(func):
    """Options that choose the cluster (shared by every command that runs on one).

    Parameters
    ----------
    func : callable
        A click command function.

    Returns
    -------
    callable
        ``func`` with the options ``--workers``, ``--threads-per-worker``, ``--memory-limit``, ``--scheduler``,
        ``--scheduler-file``, ``--gpu``, ``--timeout``, ``--config`` and ``--verbose`` added, in that order.
    """
    options = [
        click.option("--workers", type=click.IntRange(min=1), default=None,
                     help="LocalCluster worker processes (default: sized to the machine)."),
        click.option("--threads-per-worker", type=click.IntRange(min=1), default=None,
                     help="Threads per LocalCluster worker."),
        click.option("--memory-limit", default=None, help="Memory limit per LocalCluster worker, e.g. 4GiB."),
        click.option("--scheduler", default=None, metavar="ADDRESS",
                     help="Use the running scheduler at ADDRESS (tcp://host:8786)."),
        click.option("--scheduler-file", type=click.Path(dir_okay=False), default=None,
                     help="Use the running scheduler named in this scheduler file."),
        click.option("--gpu", is_flag=True, default=None,
                     help="LocalCUDACluster: one worker per GPU, CuPy blocks (needs btfdist[gpu])."),
        click.option("--timeout", type=click.FloatRange(min=0, min_open=True), default=None,
                     help="Seconds to wait for a scheduler before failing."),
        click.option("--config", "config_file", type=click.Path(dir_okay=False), default=None,
                     help="YAML file of options (sections compress, cluster; see btfdist/btfdist.yaml)."),
        click.option("-v", "--verbose", is_flag=True, default=False,
                     help="Show the cluster's log records on stderr (default: a log file, named on failure)."),
    ]
    for option in reversed(options):
        func = option(func)
    return func


def _client(config_file, verbose=False, **given):
    """A client from the cluster options, with the run's log records routed to a file unless ``verbose``."""
    global _RUN_LOG
    from .cluster import RunLog, client_from_options, dashboard_link
    from .config import resolve

    c = resolve("cluster", given, config_file=config_file)
    _RUN_LOG = RunLog(verbose).__enter__()
    try:
        with _signals_ignored():
            client = client_from_options(c)
        _RUN_LOG.attach(client)
    except BaseException:
        _RUN_LOG.__exit__(*sys.exc_info())
        raise
    link = dashboard_link(client)
    if link:
        click.echo(f"dashboard: {link}", err=True)
    return client, c["progress"]


@contextlib.contextmanager
def _signals_ignored():
    """Ignore SIGINT and SIGTERM while a LocalCluster starts its worker processes, which keep that setting.

    Ctrl-C (or a SIGTERM to the process group) then reaches only this process, which cancels the work, waits
    for running tasks, removes its temporaries and closes the cluster, instead of workers dying mid-write.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {sig: signal.signal(sig, signal.SIG_IGN) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, signal.SIG_DFL if handler is None else handler)


def job_paths(raw, out, config_file):
    """RAW and OUT as given, else from the config's ``job`` section; a usage error names what is missing.

    Parameters
    ----------
    raw : str or None
        The RAW argument (input store); None takes ``job.input``.
    out : str or None
        The OUT argument (output store); None takes ``job.output``.
    config_file : str or None
        The ``--config`` file.

    Returns
    -------
    raw : str
        The input store's path.
    out : str
        The output store's path.

    Raises
    ------
    click.UsageError
        If either is given neither on the command line nor in the config.
    """
    from .config import resolve

    job = resolve("job", {"input": raw, "output": out}, config_file=config_file)
    missing = [name for name, value in (("RAW", job["input"]), ("OUT", job["output"])) if not value]
    if missing:
        raise click.UsageError(f"missing {' and '.join(missing)}: give {' and '.join(missing)} on the command line "
                               "or job.input / job.output in the --config file")
    return job["input"], job["output"]


def _close(client):
    """Close the client and a cluster it started; then stop routing logs (the file stays after a failure)."""
    from .cluster import close_client

    failure = sys.exc_info()
    try:
        close_client(client)
    finally:
        if _RUN_LOG is not None:
            _RUN_LOG.__exit__(*failure)


@main.command()
@click.argument("raw", type=click.Path(), required=False)
@click.argument("out", type=click.Path(file_okay=False), required=False)
@click.option("-k", "--components", "k", type=click.IntRange(min=1), default=None,
              help="Number of components (default from the config: 120).")
@click.option("--preset", type=click.Choice(["fast", "balanced", "exact"]), default=None,
              help="Knob settings from the trade-off sweep (README); explicit options win over them.")
@click.option("--iters", type=click.IntRange(min=1), default=None,
              help="EM-PCA iterations per block, the cap when --tol is given [7]; at least 1 (0 would keep each "
                   "block's random start).")
@click.option("--tol", type=float, default=None,
              help="Stop a block's iterations once its leading-k subspace moves less than this (sine of the "
                   "largest principal angle between iterates) [off: every iteration]; 0 runs every iteration.")
@click.option("--oversample", type=click.IntRange(min=0), default=None,
              help="Extra columns per block; blocks hand k + oversample components to the merges [20].")
@click.option("--solver", type=click.Choice(["em", "randomized", "exact"]), default=None,
              help="Per-block solver: em (the seed's), randomized (Halko, QR-normalized power iterations), "
                   "exact (dense SVD, small blocks) [em].")
@click.option("--v", "v", type=click.Choice(["projection", "one-pass"]), default=None,
              help="V by a second pass projecting the data on U, or in one pass from each block's kept "
                   "coordinates (half the reads; error report estimated) [projection].")
@click.option("--keep", type=click.IntRange(min=1), default=None,
              help="Components kept by each merge [max(2k, k + oversample)].")
@click.option("--merge", type=click.Choice(["tree", "sequential"]), default=None,
              help="Merge order: a tree (--split-every children a node) or the seed's sequential chain [tree].")
@click.option("--block-cols", type=click.IntRange(min=1), default=None,
              help="Texels per block, rounded to whole chunks [from worker memory].")
@click.option("--split-every", type=click.IntRange(min=2), default=None, help="Children per merge node [2].")
@click.option("--seed", type=click.IntRange(min=0), default=None, help="Seed of the EM-PCA starts [0].")
@click.option("--dtype", type=click.Choice(["float32", "float64"]), default=None,
              help="Dtype of the large products [float32].")
@click.option("--tf32", is_flag=True, default=None,
              help="GPU: float32 products on TF32 tensor cores (faster; error measured in the README).")
@click.option("--reader", type=click.Choice(["auto", "zarr"]), default=None,
              help="auto: read chunk files directly (threads; pinned memory and nvCOMP on GPUs) where the "
                   "store's layout allows; zarr: through zarr-python [auto].")
@click.option("--target-rmse", type=click.FloatRange(min=0, min_open=True), default=None, metavar="X",
              help="Deliver the smallest rank <= k whose ABRDF RMSE is <= X (estimated in pass 1, verified in "
                   "pass 2; a warning line if it is not met).")
@click.option("--energy", type=click.FloatRange(min=0, max=1, min_open=True), default=None, metavar="F",
              help="Deliver the smallest rank <= k that captures the fraction F (e.g. 0.999) of the centred "
                   "energy.")
@click.option("--texels", default=None, metavar="Y0:Y1,X0:X1",
              help="Compress only this texel rectangle (reads only the chunks that overlap it).")
@click.option("--views", default=None, metavar="LIST",
              help="Only these views, e.g. 0:10,20 (every chunk holds all directions: saves compute, not reads).")
@click.option("--lights", default=None, metavar="LIST", help="Only these lights, e.g. 0:40.")
@click.option("--color", type=click.Choice(["ycocg", "ycbcr"]), default=None,
              help="Decorrelate the colour first; luma gets k components, each chroma channel --chroma-k.")
@click.option("--chroma-k", type=click.IntRange(min=1), default=None,
              help="With --color: components per chroma channel [ceil(k/4)].")
@click.option("--overwrite", is_flag=True, default=None, help="Replace an existing store at OUT.")
@click.option("--resume", is_flag=True, default=None,
              help="Continue an interrupted run from its checkpoint beside OUT: finished blocks are not recomputed.")
@click.option("--checkpoint/--no-checkpoint", default=None,
              help="Save finished blocks and merges beside OUT (.OUT.checkpoint/) for --resume [on].")
@click.option("--json", "as_json", is_flag=True, help="Print the run's summary as JSON.")
@click.option("--method", type=click.Choice(["pca", "localpca"]), default="pca", show_default=True,
              help="pca: one factorization of all texels; localpca: after it, --clusters clusters of texels with "
                   "--cluster-k components each (Mueller et al. 2003).")
@click.option("--clusters", type=click.IntRange(min=1), default=None, help="LocalPCA: number of clusters C.")
@click.option("--cluster-k", type=click.IntRange(min=1), default=None,
              help="LocalPCA: components per cluster c (less than -k).")
@click.option("--cluster-iters", type=click.IntRange(min=1), default=None,
              help="LocalPCA: cap on the rounds of k-means and of the local-PCA iteration [20].")
@cluster_options
def compress(raw, out, k, preset, iters, tol, oversample, solver, v, keep, merge, block_cols, split_every, seed, dtype,
             tf32, reader, target_rmse, energy, texels, views, lights, color, chroma_k, overwrite, resume, checkpoint,
             as_json, method, clusters, cluster_k, cluster_iters, config_file, **cluster):
    """Compress the raw BTF store RAW into the Zarr store OUT (two passes over RAW; one with --v one-pass).

    With --config FILE, RAW and OUT may come from the file's job section (job.input, job.output), as
    jobs/compress.py runs it.
    """
    import json

    from .api import check_compress_inputs, compress as run

    if target_rmse is not None and energy is not None:
        raise click.UsageError("give --target-rmse or --energy, not both")
    if color is not None and (target_rmse is not None or energy is not None):
        raise click.UsageError("--color takes k and --chroma-k, not --target-rmse / --energy")
    if chroma_k is not None and color is None:
        raise click.UsageError("--chroma-k needs --color")
    raw, out = job_paths(raw, out, config_file)
    # The API's own checks of RAW, OUT, the options and the crop, before a cluster starts.
    options = dict(k=k, iters=iters, keep=keep, block_cols=block_cols, split_every=split_every, seed=seed,
                   dtype=dtype, tf32=tf32, reader=reader, overwrite=overwrite, tol=tol, oversample=oversample,
                   solver=solver, v=v, merge=merge, preset=preset, resume=resume, checkpoint=checkpoint)
    inputs = check_compress_inputs(raw, out, config_file=config_file, texels=texels, views=views, lights=lights,
                                   **options)
    from .localpca import check_method_options

    localpca = check_method_options(method, clusters, cluster_k, cluster_iters, inputs,
                                    others=dict(target_rmse=target_rmse, energy=energy, texels=texels, views=views,
                                                lights=lights, color=color, chroma_k=chroma_k))
    client, progress = _client(config_file, **cluster)
    try:
        ds = run(raw, out, client=client, progress=progress, config_file=config_file, target_rmse=target_rmse,
                 energy=energy, texels=texels, views=views, lights=lights, color=color, chroma_k=chroma_k,
                 **options, **localpca)
    finally:
        _close(client)
    if localpca:
        from .localpca import summary_line

        click.echo(json.dumps(dict(out=str(out), **{key: ds.attrs[key] for key in (
            "parameters", "timings_s", "bytes_read", "error_report", "clustering_rounds")}), indent=2, allow_nan=False)
                   if as_json else summary_line(out, ds))
        return
    summary = {"out": str(out), "parameters": ds.attrs["parameters"], "timings_s": ds.attrs["timings_s"],
               "bytes_read": ds.attrs["bytes_read"], "error_report": ds.attrs["error_report"]}
    if color is not None:
        summary["channel_ranks"] = ds.attrs["channel_ranks"]
        if as_json:
            click.echo(json.dumps(summary, indent=2, allow_nan=False))
        else:
            ranks = ", ".join(f"{c} {r}" for c, r in summary["channel_ranks"].items())
            click.echo(f"wrote {out}: {color} with per-channel ranks {ranks}; {ds.attrs['passes_over_data']} passes; "
                       f"`btfdist evaluate` gives the RGB error")
        return
    if "rank_selection" in ds.attrs:
        summary["rank_selection"] = ds.attrs["rank_selection"]
        if "warning" in summary["rank_selection"]:   # the run's own warnings went to its log file
            click.echo(f"warning: {summary['rank_selection']['warning']}", err=True)
    if as_json:
        click.echo(json.dumps(summary, indent=2, allow_nan=False))
        return
    p, e, t = summary["parameters"], summary["error_report"], summary["timings_s"]
    blocks = (f"1 block of {p['largest_block_cols']} texels" if p["n_blocks"] == 1
              else f"{p['n_blocks']} blocks of <= {p['largest_block_cols']} texels")
    delivered = ds.sizes["component"]
    chosen = f"k={delivered} (chosen by target; at most {p['k']})" if "rank_selection" in summary else f"k={p['k']}"
    second = (f"pass 2 {t['pass2_project']:.1f} s" if "pass2_project" in t
              else f"V in one pass {t['one_pass_v']:.1f} s")
    click.echo(f"wrote {out}: {chosen}, {blocks}, "
               f"{p['backend']}; iterations per block {_span(p['block_iterations'])}; "
               f"pass 1 {t['pass1_fit']:.1f} s, {second}, "
               f"total {t['total']:.1f} s; ABRDF RMSE {e['abrdf_rmse']:.4g}, "
               f"relative Frobenius error {e['relative_frobenius_error']:.4g}")


def _span(values) -> str:
    """``3`` or ``3-7``: the range of a list of counts."""
    lo, hi = min(values), max(values)
    return str(lo) if lo == hi else f"{lo}-{hi}"


@main.command()
@click.argument("raw", type=click.Path())
@click.argument("compressed", type=click.Path())
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON.")
@click.option("--plots", "plots", type=click.Path(file_okay=False), default=None, metavar="DIR",
              help="Write spectrum, error-against-rank, per-texel and per-direction error PNGs into DIR "
                   "(and report the ABRDF RMSE of every prefix of the components).")
@cluster_options
def evaluate(raw, compressed, as_json, plots, config_file, **cluster):
    """Error report of COMPRESSED against RAW: ABRDF RMSE, relative Frobenius error, PSNR, captured energy."""
    import json

    from .api import check_evaluate_inputs, evaluate as run

    check_evaluate_inputs(raw, compressed)
    if plots is not None:
        from .btf.plots import check_plot_dir

        check_plot_dir(plots, [raw, compressed])
    client, progress = _client(config_file, **cluster)
    try:
        report = run(raw, compressed, client=client, progress=progress, plots=plots)
    finally:
        _close(client)
    if as_json:
        click.echo(json.dumps(report, indent=2, allow_nan=False))
        return
    for key in ("abrdf_rmse", "relative_frobenius_error", "psnr_db", "captured_energy", "n_components",
                "n_rows", "n_columns", "n_blocks", "seconds"):
        value = "infinite (exact)" if key == "psnr_db" and report[key] is None else report[key]
        click.echo(f"{key:<26} {value:.6g}" if isinstance(value, float) else f"{key:<26} {value}")
    for path in report.get("plots", []):
        click.echo(f"wrote {path}")


@main.command()
@click.option("--dir", "workdir", type=click.Path(file_okay=False), default="btfdist-demo", show_default=True,
              help="Where the demo's stores go.")
@click.option("--material", type=click.Choice(["brick", "grass", "gravel"]), default="brick", show_default=True)
@click.option("--size", type=click.IntRange(min=4), default=32, show_default=True, help="Texels along y and x.")
@click.option("--sampling", type=click.Choice(["ubo2003", "ubo2014"]), default="ubo2003", show_default=True)
@click.option("-k", "--components", "k", type=click.IntRange(min=1), default=16, show_default=True)
@click.option("--workers", type=click.IntRange(min=1), default=None, help="LocalCluster workers.")
def demo(workdir, material, size, sampling, k, workers):
    """Synthesize a small BTF, compress it on a LocalCluster with NumPy, evaluate it, print a summary."""
    from .demo import run_demo

    run_demo(workdir, material=material, size=size, sampling=sampling, k=k, workers=workers, echo=click.echo)


def _range(text):
    """``"5"`` -> 5, ``"2:10"`` -> slice(2, 10), None -> None."""
    if text is None:
        return None
    try:
        if ":" in text:
            a, b = text.split(":", 1)
            return slice(int(a) if a else None, int(b) if b else None)
        return int(text)
    except ValueError:
        raise click.BadParameter(f"{text!r} is not an index or a range A:B") from None


@main.command()
@click.argument("compressed", type=click.Path())
@click.argument("out", type=click.Path(dir_okay=False))
@click.option("--view", "view", default=None, help="View index or range A:B [all].")
@click.option("--light", "light", default=None, help="Light index or range A:B [all].")
@click.option("--view-dir", type=(float, float), default=None, metavar="THETA PHI",
              help="The view nearest to this direction (degrees), instead of --view.")
@click.option("--light-dir", type=(float, float), default=None, metavar="THETA PHI",
              help="The light nearest to this direction (degrees), instead of --light.")
@click.option("--y", "y", default=None, help="Texel rows, index or range A:B [all].")
@click.option("--x", "x", default=None, help="Texel columns, index or range A:B [all].")
@click.option("--exposure", type=click.FloatRange(min=0.0, min_open=True), default=None,
              help="PNG only: linear scale before sRGB encoding [from the data].")
@click.option("--overwrite", is_flag=True, help="Replace an existing OUT.")
def decode(compressed, out, view, light, view_dir, light_dir, y, x, exposure, overwrite):
    """Decode part of the compressed BTF COMPRESSED into OUT (.png for one view/light pair, or .npy)."""
    from .btf.compressed import open_compressed
    from .btf.decode import check_decoded_output, decode as run, nearest_direction, write_decoded

    if view is not None and view_dir is not None or light is not None and light_dir is not None:
        raise click.UsageError("give an index or a direction for view and light, not both")
    ds = open_compressed(compressed)
    check_decoded_output(out, [compressed], overwrite=overwrite)  # before decoding
    v = nearest_direction(ds, "view", *view_dir) if view_dir else _range(view)
    l_ = nearest_direction(ds, "light", *light_dir) if light_dir else _range(light)
    decoded = run(ds, view=v, light=l_, y=_range(y), x=_range(x))
    path = write_decoded(decoded, out, exposure=exposure, overwrite=overwrite)
    click.echo(f"wrote {path} ({' x '.join(str(n) for n in decoded.shape)} values)")


@main.command("import-images")
@click.argument("src", type=click.Path())
@click.argument("out", type=click.Path(file_okay=False))
@click.option("--layout", type=click.Choice(["auto", "ubo2003", "utia"]), default="auto", show_default=True,
              help="File naming: UBO2003 tl{t}_pl{p}_tv{t}_pv{p}.* or UTIA tv{t}_pv{p}/tl..._pv{p}.*.")
@click.option("--transfer", type=click.Choice(["auto", "srgb", "linear"]), default="auto", show_default=True,
              help="8-bit images are sRGB by default; float images are linear.")
@click.option("--overwrite", is_flag=True, help="Replace an existing store at OUT.")
def import_images(src, out, layout, transfer, overwrite):
    """Import a measured BTF stored as images (a folder or zip SRC) into the raw Zarr store OUT."""
    from .btf.images import import_images as run

    click.echo(f"wrote {run(src, out, layout=layout, transfer=transfer, overwrite=overwrite)}")


@main.command("export-dfmf")
@click.argument("compressed", type=click.Path())
@click.argument("out", type=click.Path(dir_okay=False))
@click.option("--scalar", type=click.Choice(["float16", "float32"]), default="float32", show_default=True)
@click.option("--overwrite", is_flag=True, help="Replace an existing file at OUT.")
def export_dfmf(compressed, out, scalar, overwrite):
    """Write the compressed BTF COMPRESSED as a Bonn DFMF file OUT (readable by btflib and pysmtb)."""
    from .btf.compressed import open_compressed
    from .btf.dfmf import export_dfmf as run

    click.echo(f"wrote {run(open_compressed(compressed), out, scalar=scalar, overwrite=overwrite)}")


@main.command("import-dfmf")
@click.argument("src", type=click.Path(dir_okay=False))
@click.argument("out", type=click.Path(file_okay=False))
@click.option("--orthonormalize", is_flag=True, help="Re-factor so U and V are orthonormal in float64.")
@click.option("--overwrite", is_flag=True, help="Replace an existing store at OUT.")
def import_dfmf(src, out, orthonormalize, overwrite):
    """Read the Bonn DFMF file SRC into a compressed-BTF Zarr store OUT."""
    from .btf.compressed import write_compressed
    from .btf.dfmf import import_dfmf as run
    from .btf.output import check_output

    check_output(out, [src], overwrite=overwrite)  # before reading SRC
    click.echo(f"wrote {write_compressed(run(src, orthonormalize=orthonormalize), out, overwrite=overwrite)}")


@main.group()
def bench():
    """Benchmarks that are features: sweeps whose tables choose the defaults."""


@bench.command("tradeoff")
@click.option("--config", "config_file", type=click.Path(dir_okay=False, exists=True), default=None,
              help="YAML sweep definition [configs/tradeoff.yaml of the source tree, else the packaged copy].")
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

    from .tradeoff import default_config_path, load_config, run_sweep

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


if __name__ == "__main__":
    main()
