"""`btfdist compress` on GPU workers (dask-cuda) against NumPy workers, on one synthetic Zarr store.

    python jobs/bench_gpu_cluster.py --size 128 --sampling ubo2003 -k 120 --out DIR
Configurations: gpu (LocalCUDACluster, one worker per GPU), gpu-shared (two plain worker processes that
both use GPU 0 through CuPy), numpy (a LocalCluster of 4 x 4 NumPy workers).
"""

import argparse
import json
import os
import time



def main():
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--sampling", default="ubo2003")
    p.add_argument("-k", type=int, default=120)
    p.add_argument("--workdir", default="/tmp/btfdist-gpu-bench")
    p.add_argument("--configs", default="gpu,gpu-shared,numpy")
    p.add_argument("--out", required=True)
    a = p.parse_args()
    from distributed import Client, LocalCluster

    from btfdist.api import compress
    from btfdist.synth.materials import write_synthetic

    os.makedirs(a.workdir, exist_ok=True)
    raw = os.path.join(a.workdir, f"brick-{a.size}-{a.sampling}.zarr")
    t = time.perf_counter()
    if not os.path.exists(raw):
        write_synthetic(raw, "brick", a.size, a.sampling, 0, noise=0.01)
    t_synth = time.perf_counter() - t
    rows = []
    for config in a.configs.split(","):
        backend = None
        if config == "gpu":
            from dask_cuda import LocalCUDACluster

            cluster = LocalCUDACluster(dashboard_address=None)
        elif config == "gpu-shared":  # dask-cuda refuses "0,0": two plain workers that both see device 0
            cluster = LocalCluster(n_workers=2, threads_per_worker=1, dashboard_address=None)
            backend = "cupy"
        else:
            cluster = LocalCluster(n_workers=4, threads_per_worker=4, dashboard_address=None)
        with cluster, Client(cluster) as client:
            n_workers = len(client.scheduler_info()["workers"])
            t = time.perf_counter()
            ds = compress(raw, os.path.join(a.workdir, f"c-{config}.zarr"), k=a.k, client=client, overwrite=True,
                          backend=backend)
            sec = time.perf_counter() - t
        attrs = ds.attrs
        rows.append({"config": config, "workers": n_workers, "seconds": sec,
                     "pass1_s": attrs["timings_s"]["pass1_fit"], "pass2_s": attrs["timings_s"]["pass2_project"],
                     "gb_per_s": attrs["bytes_read"] / sec / 1e9, "abrdf_rmse": attrs["error_report"]["abrdf_rmse"],
                     "n_blocks": attrs["parameters"]["n_blocks"], "block_cols": attrs["parameters"]["block_cols"]})
        print(rows[-1], flush=True)
    meta = {"store": os.path.basename(raw), "k": a.k, "shape": list(ds["U"].shape[:3]) + list(ds["V"].shape[:2]),
            "bytes": attrs["bytes_read"] // 2, "synth_s": t_synth}
    with open(a.out + ".json", "w") as f:
        json.dump({"meta": meta, "rows": rows}, f, indent=2)
    lines = [f"Store {meta['store']} ({meta['bytes'] / 1e9:.2f} GB, shape {meta['shape']}), k = {a.k}", "",
             "| config | workers | blocks | total (s) | pass 1 (s) | pass 2 (s) | GB/s (2 passes) | ABRDF RMSE |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['config']} | {r['workers']} | {r['n_blocks']} | {r['seconds']:.2f} | {r['pass1_s']:.2f} | "
                     f"{r['pass2_s']:.2f} | {r['gb_per_s']:.2f} | {r['abrdf_rmse']:.6g} |")
    with open(a.out + ".md", "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
