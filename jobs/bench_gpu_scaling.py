"""Several GPUs of one host: the model from one GPU's measured stages, and the run for when such machines are
lent (issue 22).

    python jobs/bench_gpu_scaling.py --model benchmarks/results/gpu-command.json          # model only
    python jobs/bench_gpu_scaling.py --run --gpus 1,2,4,8 --out $OUT/gpu-scaling           # a multi-GPU host

The model (:func:`model_rows`) takes the profiled one-GPU run of ``jobs/bench_gpu_command.py`` (its stage
sums: reading, EM-PCA, merges, projection) and the transfers measured with several workers on one GPU, and
spreads them over G GPUs, one worker each, as btfdist's plan does (blocks over the workers, the merge tree
over the blocks, U sent to every worker):

- reading: the host delivers ``read_gb_s_host`` (the page cache's rate, measured with 16 reader threads; a
  bound on all GPUs together) and each GPU takes what one worker read at (its measured read rate);
- EM-PCA and the projection: their one-GPU seconds over G (the blocks divide evenly);
- merges: log2(blocks) levels, of which the top log2(G) cross GPUs, each moving one eigenspace (the bytes
  measured per level) at ``link_gb_s`` (TCP on one host, or NVLink through UCX);
- U to every worker: its bytes x (G - 1) at ``link_gb_s``; the finish (V rotated and written) as measured.

The run (``--run``) starts a LocalCUDACluster over the first G GPUs for each G, compresses the same store,
and records seconds, stages and the transfers per merge level beside the model's prediction.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

GB = 1e9
#: Host read rate of page-cached chunk files into pinned memory, 16 threads (DESIGN.md section 4, an H200).
HOST_READ_GB_S = 41.6


def _profiled(result: dict) -> dict | None:
    return next((r for r in result.get("rows", []) if r.get("stages") and "error" not in r
                 and r.get("part") == "compute"), None)


def _stage(stages: dict, name: str) -> float:
    return sum(s.get(name, {}).get("seconds", 0.0) for s in stages.values())


def model_rows(result: dict, gpus=(1, 2, 4, 8), *, link_gb_s: float | None = None,
               host_read_gb_s: float = HOST_READ_GB_S) -> list[dict]:
    """Modelled seconds of one compress on G GPUs of one host from a one-GPU profiled run.

    Parameters
    ----------
    result : dict
        The JSON of ``jobs/bench_gpu_command.py`` (rows with a profiled ``compute`` row and, optionally,
        ``shared`` rows with transfers).
    gpus : sequence of int
        The G to model.
    link_gb_s : float, optional
        GB/s between GPUs for eigenspaces and U; default the rate the shared-GPU run's transfers achieved
        (else 5 GB/s, TCP on one host).
    host_read_gb_s : float
        What the host can deliver to all GPUs together.

    Returns
    -------
    list of dict
        Per G: ``seconds``, ``pass1_s``, ``pass2_s``, ``finish_s``, ``read_gb_s``, ``assumption``.
    """
    row = _profiled(result)
    if row is None:
        return []
    stages = row["stages"]
    data = float(row.get("bytes") or result.get("store", {}).get("bytes") or 0)
    kept = bool((row.get("one_read") or {}).get("kept"))
    threads = max(1, len(stages)) * 2
    read_s = _stage(stages, "read block")
    em_s = _stage(stages, "EM-PCA")
    merge_s = _stage(stages, "merge")
    proj_s = _stage(stages, "projection")
    n_blocks = int(row.get("n_blocks") or 1)
    # What one worker's reads achieved (its task threads overlap: the wall of pass 1 bounds it from below).
    read_bytes = data if kept else data / 2
    gpu_read = read_bytes / max(read_s / threads, 1e-9) / GB
    shared = [r for r in result.get("rows", []) if r.get("transfers") and "error" not in r]
    space_bytes, link = None, link_gb_s
    for r in shared:
        t = r["transfers"].get("empca-block")
        if t and t["keys"]:
            space_bytes = t["bytes"] / t["keys"]
            if link is None and t["seconds"] > 0 and t["bytes"] > 1e7:   # small transfers measure latency
                link = t["bytes"] / t["seconds"] / GB
    link = link or 5.0
    m = (result.get("store", {}).get("shape") or [1, 1, 1])[:3]
    rows_m = int(m[0] * m[1] * m[2])
    k = int(result.get("args", {}).get("k") or 120)
    u_bytes = rows_m * k * 8
    space_bytes = space_bytes or rows_m * 2 * k * 8
    finish = float(row.get("finish_s") or 0.0)
    out = []
    for g in gpus:
        blocks = max(n_blocks, 2 * g)
        read_rate = min(g * gpu_read, host_read_gb_s)
        reads = (1 if kept else 2) * data / read_rate / GB
        cross = math.ceil(math.log2(g)) if g > 1 else 0
        merges = merge_s / max(n_blocks - 1, 1) * math.ceil(math.log2(blocks)) + cross * space_bytes / (link * GB)
        p1 = max((reads if kept else reads / 2), em_s / g / 2) + merges
        p2 = proj_s / g / 2 + (0 if kept else reads / 2) + (g - 1) * u_bytes / (link * GB)
        out.append({"gpus": g, "pass1_s": p1, "pass2_s": p2, "finish_s": finish, "seconds": p1 + p2 + finish,
                    "read_gb_s": read_rate, "link_gb_s": link,
                    "assumption": f"{'one read' if kept else 'two reads'}; reads at min({g} x {gpu_read:.1f}, "
                                  f"{host_read_gb_s:.1f}) GB/s; {cross} merge level(s) across GPUs at "
                                  f"{link:.1f} GB/s"})
    return out


def run_scaling(raw, gpus, k: int, out: str) -> dict:
    """One LocalCUDACluster per G (the first G GPUs), the same store, the stages and transfers recorded."""
    from dask_cuda import LocalCUDACluster
    from distributed import Client

    from btfdist import profiling
    from btfdist.api import compress
    from btfdist.runtime.transfers import clear_transfers, transfers_by_prefix

    rows = []
    for g in gpus:
        devices = ",".join(map(str, range(g)))
        with LocalCUDACluster(CUDA_VISIBLE_DEVICES=devices, dashboard_address=None, threads_per_worker=2) as cluster, \
                Client(cluster) as client:
            for label in ("warm-up", "run", "profiled"):
                client.run(profiling.enable, label == "profiled")
                clear_transfers(client)
                t = time.perf_counter()
                ds = compress(str(raw), out + f"-{g}.zarr", k=k, client=client, overwrite=True)
                seconds = time.perf_counter() - t
                row = {"gpus": g, "label": label, "seconds": seconds, "pass1_s": ds.attrs["timings_s"]["pass1_fit"],
                       "pass2_s": ds.attrs["timings_s"].get("pass2_project"), "n_blocks": ds.attrs["parameters"]["n_blocks"],
                       "one_read": ds.attrs["parameters"]["one_read"]["kept"],
                       "abrdf_rmse": ds.attrs["error_report"]["abrdf_rmse"],
                       "transfers": transfers_by_prefix(client, clear=True)}
                if label == "profiled":
                    row["stages"] = client.run(profiling.snapshot, reset=True)
                rows.append(row)
                print({k: v for k, v in row.items() if k not in ("stages", "transfers")}, flush=True)
    return {"rows": rows}


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", help="a gpu-command.json to model from")
    p.add_argument("--link-gb-s", type=float, default=None)
    p.add_argument("--run", action="store_true", help="run on this host's GPUs")
    p.add_argument("--gpus", default="1,2,4,8")
    p.add_argument("--store", help="the raw store (default: write the seed-size one)")
    p.add_argument("-k", type=int, default=120)
    p.add_argument("--out", default="gpu-scaling")
    a = p.parse_args()
    gpus = [int(g) for g in a.gpus.split(",")]
    if a.model:
        rows = model_rows(json.loads(Path(a.model).read_text()), gpus, link_gb_s=a.link_gb_s)
        for r in rows:
            print(f"{r['gpus']} GPU(s): {r['seconds']:.2f} s (pass 1 {r['pass1_s']:.2f}, pass 2 {r['pass2_s']:.2f}, "
                  f"finish {r['finish_s']:.2f}); {r['assumption']}")
    if a.run:
        import cupy

        have = cupy.cuda.runtime.getDeviceCount()
        gpus = [g for g in gpus if g <= have]
        raw = a.store
        if raw is None:
            from btfdist.synth.lowrank import write_lowrank

            raw = write_lowrank("/tmp/btfdist-scaling/lowrank-512-95.zarr", size=512, directions=95, rank=200,
                                noise=0.01, overwrite=True)
        result = run_scaling(raw, gpus, a.k, a.out)
        if a.model:
            result["model"] = model_rows(json.loads(Path(a.model).read_text()), gpus, link_gb_s=a.link_gb_s)
        Path(a.out + ".json").write_text(json.dumps(result, indent=2, default=str))
        print(f"wrote {a.out}.json")
    if not (a.model or a.run):
        sys.exit("error: give --model FILE, --run, or both")


if __name__ == "__main__":
    main()
