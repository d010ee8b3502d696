"""Per-channel ranks after a colour decorrelation against the same storage spent on RGB.

For each synthetic BTF (two materials, two shapes: many directions and few texels, and a direction subset
with more texels than rows) and each (luma k, chroma k): `btfdist compress --color ycocg` (and ycbcr), then
the joint RGB compression whose storage (numbers in U, S, V and the mean) is closest to it from below and
from above, all evaluated in RGB (ABRDF RMSE) on the same LocalCluster.

    python jobs/bench_color.py [--workers 1 --threads 2] [--out benchmarks/results/color-decorrelation]
"""

import argparse
import json
import os
import platform
import tempfile
import time


RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "benchmarks", "results")

# (material, texels, views, lights): 32^2 texels x all 81 x 81 directions (m = 19683 > n = 1024), and
# 64^2 texels x the first 21 views and lights (m = 1323 < n = 4096), as a renderer's subset would be.
SCENES = [("brick", 32, None, None), ("grass", 32, None, None), ("brick", 64, "0:21", "0:21"),
          ("gravel", 64, "0:21", "0:21")]
RANKS = [(16, 4), (32, 8)]


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--noise", type=float, default=0.01)
    p.add_argument("--out", default=os.path.join(RESULTS, "color-decorrelation"))
    a = p.parse_args()

    from distributed import Client, LocalCluster

    import btfdist
    from btfdist.model.percolor import storage_values
    from btfdist.synth.materials import write_synthetic

    rows = []
    with tempfile.TemporaryDirectory() as tmp, \
            LocalCluster(n_workers=a.workers, threads_per_worker=a.threads, dashboard_address=":0") as cluster, \
            Client(cluster) as client:
        for material, size, views, lights in SCENES:
            raw = os.path.join(tmp, f"{material}-{size}.zarr")
            write_synthetic(raw, material, size, "ubo2003", 0, noise=a.noise, overwrite=True)
            scene = f"{material} {size}^2" + ("" if views is None else f", views {views}, lights {lights}")

            def run(label, **kw):
                out = os.path.join(tmp, "out.zarr")
                t0 = time.perf_counter()
                ds = btfdist.compress(raw, out, client=client, views=views, lights=lights, overwrite=True, **kw)
                seconds = time.perf_counter() - t0
                rep = btfdist.evaluate(raw, out, client=client)
                row = {"scene": scene, "method": label, "storage": storage_values(ds), "seconds": seconds,
                       "abrdf_rmse": rep["abrdf_rmse"], "relative_frobenius_error": rep["relative_frobenius_error"],
                       "m": rep["n_rows"], "n": rep["n_columns"], **kw}
                print(json.dumps(row), flush=True)
                rows.append(row)
                return row

            for k, chroma in RANKS:
                pc = run(f"ycocg Y {k} + Co/Cg {chroma}", k=k, color="ycocg", chroma_k=chroma)
                if (k, chroma) == (32, 8):
                    run(f"ycbcr Y {k} + Cb/Cr {chroma}", k=k, color="ycbcr", chroma_k=chroma)
                m, n = pc["m"], pc["n"]
                # Joint RGB storage: k (m + n + 1) + m. The ranks just below and above the per-channel storage.
                below = max(1, (pc["storage"] - m) // (m + n + 1))
                for k_rgb in sorted({below, below + 1}):
                    run(f"rgb joint k {k_rgb}", k=k_rgb)
    meta = {"commit": os.environ.get("BENCH_COMMIT", ""), "machine": platform.node(), "cpu": platform.processor() or platform.machine(),
            "cores": os.cpu_count(), "cluster": f"LocalCluster {a.workers} x {a.threads} threads, NumPy",
            "noise": a.noise, "sampling": "ubo2003", "iters": 15, "dtype": "float32"}
    with open(a.out + ".json", "w") as f:
        json.dump({"meta": meta, "rows": rows}, f, indent=2)
    with open(a.out + ".md", "w") as f:
        f.write("# Per-channel ranks after colour decorrelation against RGB at the same storage\n\n")
        f.write(f"`python jobs/bench_color.py` on {meta['machine']} ({meta['cores']} cores, {meta['cluster']}); "
                f"synthetic BTFs (`btfdist synth`, UBO2003 sampling, noise {a.noise}), float32, 15 EM iterations. "
                "Storage = numbers stored in U, S, V and the mean (per channel for the decorrelated models). "
                "ABRDF RMSE measured in RGB by `btfdist evaluate` against the raw data.\n\n")
        f.write("| scene | m x n | method | storage (values) | ABRDF RMSE | rel. Frobenius | compress (s) |\n")
        f.write("|---|---|---|---|---|---|---|\n")
        for r in rows:
            f.write(f"| {r['scene']} | {r['m']} x {r['n']} | {r['method']} | {r['storage']} | {r['abrdf_rmse']:.5g} | "
                    f"{r['relative_frobenius_error']:.4g} | {r['seconds']:.1f} |\n")
    print(f"wrote {a.out}.json and {a.out}.md")


if __name__ == "__main__":
    main()
