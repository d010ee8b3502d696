"""Peak memory and wall time of writing synthetic BTF stores of growing size.

Each size runs in its own Python process (so one run's peak cannot hide another's); the child reports its
peak RSS (``getrusage``), the parent also samples the child's RSS with psutil. The stores are written with
the default local threaded scheduler and deleted afterwards. Results go to
``benchmarks/results/synth_memory.{json,md}``.

    python jobs/bench_synth_memory.py                      # 0.5, 1, 2 and 4 GB of UBO2003 brick
    python jobs/bench_synth_memory.py --sizes-gb 0.1 0.2   # quicker
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"


def child(args) -> None:
    """Write one store and print a JSON line with timings and memory."""
    import psutil

    from btfdist.synth.materials import synthesize, write_synthetic

    rss_before = psutil.Process().memory_info().rss
    start = time.perf_counter()
    path = write_synthetic(args.out, args.material, args.size, args.sampling)
    wall = time.perf_counter() - start
    ds = synthesize(args.material, args.size, args.sampling)
    on_disk = sum(f.stat().st_size for f in Path(path).rglob("*") if f.is_file())
    print(json.dumps({
        "size": args.size, "shape": list(ds["btf"].shape), "nbytes": int(ds["btf"].nbytes),
        "chunk_bytes": int(math.prod(ds["btf"].data.chunksize) * 4), "n_chunks": int(ds["btf"].data.npartitions),
        "on_disk_bytes": on_disk, "wall_s": wall, "rss_after_imports_bytes": rss_before,
        # ru_maxrss is in KiB on Linux
        "peak_rss_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
    }))


def run_one(size: int, args, workdir: Path) -> dict:
    import psutil

    out = workdir / f"synth-{size}.zarr"
    command = [sys.executable, __file__, "--child", "--size", str(size), "--out", str(out),
               "--material", args.material, "--sampling", args.sampling]
    load_before = os.getloadavg()[0]
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    sampled = 0
    ps = psutil.Process(proc.pid)
    while proc.poll() is None:
        try:
            sampled = max(sampled, ps.memory_info().rss)
        except psutil.NoSuchProcess:
            break
        time.sleep(0.05)
    stdout, stderr = proc.communicate()
    shutil.rmtree(out, ignore_errors=True)  # disk matters: keep no store
    if proc.returncode != 0:
        raise RuntimeError(f"child for size {size} failed:\n{stderr}")
    result = json.loads(stdout.strip().splitlines()[-1])
    result["sampled_peak_rss_bytes"] = sampled
    # The machine may be shared: the load average tells how much of the wall time was ours.
    result["load_avg_1min"] = [round(load_before, 2), round(os.getloadavg()[0], 2)]
    return result


def machine() -> dict:
    import dask
    import numpy
    import psutil
    import xarray
    import zarr

    return {
        "cpus": os.cpu_count(), "memory_gib": round(psutil.virtual_memory().total / 2**30, 1),
        "platform": platform.platform(), "python": platform.python_version(), "numpy": numpy.__version__,
        "dask": dask.__version__, "zarr": zarr.__version__, "xarray": xarray.__version__,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes-gb", type=float, nargs="+", default=[0.5, 1, 2, 4],
                        help="target uncompressed sizes in GB (1e9 bytes)")
    parser.add_argument("--material", default="brick")
    parser.add_argument("--sampling", default="ubo2003")
    parser.add_argument("--workdir", type=Path, default=None, help="where the stores go (default: a temp dir)")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--size", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--out", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args)
        return

    from btfdist.model.directions import direction_set

    n = len(direction_set(args.sampling))
    column = n * n * 3 * 4  # bytes per texel, float32 RGB
    sizes = [max(1, round(math.sqrt(gb * 1e9 / column))) for gb in args.sizes_gb]
    workdir = Path(tempfile.mkdtemp(prefix="bench-synth-", dir=args.workdir))
    try:
        rows = []
        for size in sizes:
            row = run_one(size, args, workdir)
            rows.append(row)
            print(f"size {size}: {row['nbytes'] / 1e9:.2f} GB in {row['wall_s']:.1f} s, "
                  f"peak RSS {row['peak_rss_bytes'] / 2**20:.0f} MiB", flush=True)
    finally:
        shutil.rmtree(workdir, ignore_errors=True)
    report = {"benchmark": "synth_memory", "material": args.material, "sampling": args.sampling,
              "scheduler": "dask threaded (default)", "machine": machine(), "runs": rows}
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "synth_memory.json").write_text(json.dumps(report, indent=2) + "\n")
    (RESULTS / "synth_memory.md").write_text(markdown(report))
    print(markdown(report))


def markdown(report: dict) -> str:
    m = report["machine"]
    lines = [
        "# Peak memory of writing synthetic BTF stores",
        "",
        f"`python jobs/bench_synth_memory.py`: `write_synthetic` of material `{report['material']}`, sampling "
        f"`{report['sampling']}` (float32 RGB), one process per size, {report['scheduler']} scheduler. "
        f"Machine: {m['cpus']} cores, {m['memory_gib']} GiB RAM ({m['platform']}); Python {m['python']}, "
        f"NumPy {m['numpy']}, dask {m['dask']}, zarr {m['zarr']}, xarray {m['xarray']}.",
        "",
        "| texels | shape (view, light, channel, y, x) | data (GB) | on disk (GB) | chunks x MiB | wall (s) "
        "| RSS after imports (MiB) | peak RSS (MiB) | sampled peak (MiB) | load avg before/after |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in report["runs"]:
        lines.append(
            f"| {r['size']}² | {tuple(r['shape'])} | {r['nbytes'] / 1e9:.2f} | {r['on_disk_bytes'] / 1e9:.2f} "
            f"| {r['n_chunks']} x {r['chunk_bytes'] / 2**20:.0f} | {r['wall_s']:.1f} "
            f"| {r['rss_after_imports_bytes'] / 2**20:.0f} | {r['peak_rss_bytes'] / 2**20:.0f} "
            f"| {r['sampled_peak_rss_bytes'] / 2**20:.0f} | {r['load_avg_1min'][0]:.1f} / {r['load_avg_1min'][1]:.1f} |"
        )
    lines += ["", "Peak RSS is the child's `getrusage` maximum (imports included); the sampled peak is the parent's "
              "psutil reading every 50 ms. Each chunk is rendered by its own task and written as it is done, so the "
              "peak follows the chunk size and the number of threads, not the store size. Wall times are only "
              "indicative: the 1-minute load average shows other work sharing the cores; the cost of a chunk also "
              "grows with the relief in texels (fixed in photo pixels, so larger below 256 texels per side).", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
