"""The seed paper's LocalPCA comparison (its Table 1, lower part) on this machine's CPU: LocalPCA with the block
factorization (`btfdist compress --method localpca` on a LocalCluster) against LocalPCA computed directly on
the full matrix (k-means++ / k-means / Mueller's iteration on the columns of M themselves, float64 dense SVD
per cluster, in memory), and against full-matrix compressions at the same number of stored floats (btfdist
compress, and the exact truncated SVD).

    python jobs/bench_localpca.py [--size 32 --sampling ubo2003 -k 32 --clusters 8 --cluster-k 4]

Writes benchmarks/results/localpca.json and localpca.md.
"""

import argparse
import json
import os
import platform
import sys
import tempfile
import time


import numpy as np

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "benchmarks", "results")


def abrdf_rmse(M, approx):
    return float(np.sqrt(((M.astype(np.float64) - approx) ** 2).mean(axis=0)).mean())


def direct_localpca(M, C, c, seed, iters):
    """LocalPCA on the columns of M themselves (d = m), float64 exact SVD per cluster, in memory."""
    from btfdist.linalg.localpca import local_pca, project_clusters, reconstruct_clusters

    t = time.perf_counter()
    fit = local_pca(M.T.astype(np.float64), C, c, seed=seed, iters=iters)
    W = project_clusters(M.astype(np.float64), fit.labels, fit.model.means, fit.model.bases)
    approx = reconstruct_clusters(fit.labels, fit.model.means, fit.model.bases, W)
    return time.perf_counter() - t, approx, fit


def full_row(btfdist, raw, out, client, m, n, k):
    t = time.perf_counter()
    full = btfdist.compress(raw, out, k=k, client=client)
    return dict(method=f"btfdist compress, full matrix, k={k} (same stored floats as the row above)",
                seconds=time.perf_counter() - t, abrdf_rmse=full.attrs["error_report"]["abrdf_rmse"],
                stored_floats=m + k * (m + n + 1), passes_over_data=2)


def main():
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--size", type=int, default=32)
    p.add_argument("--sampling", default="rings19",
                   help="ubo2003, ubo2014, or rings19: 19 directions on 3 rings (theta 0, 30, 60), m = 1083 rows, "
                        "small enough for the direct method on 2 cores")
    p.add_argument("-k", type=int, default=32)
    p.add_argument("--clusters", type=int, default=8)
    p.add_argument("--cluster-k", type=int, default=4)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--extra", default="3x4,16x2",
                   help="further CxC' settings run with btfdist only (LocalPCA and the full PCA of equal storage)")
    p.add_argument("--out", default=os.path.join(RESULTS, "localpca"))
    a = p.parse_args()

    from distributed import Client, LocalCluster

    load_start = os.getloadavg()

    import btfdist
    from btfdist.model.layout import as_matrix
    from btfdist.io.stores import open_btf
    from btfdist.synth.materials import MATERIALS, Mosaic, write_synthetic
    from btfdist.linalg.localpca import equal_storage_rank, stored_floats
    from sklearn.metrics import adjusted_rand_score

    material = Mosaic("brick-grass-gravel", (MATERIALS["brick"], MATERIALS["grass"], MATERIALS["gravel"]), cells=4)
    rows = []
    with tempfile.TemporaryDirectory(dir=os.environ.get("TMPDIR")) as tmp, \
            LocalCluster(n_workers=a.workers, threads_per_worker=1, host="127.0.0.1", dashboard_address=":0") as lc, \
            Client(lc) as client:
        raw = os.path.join(tmp, "raw.zarr")
        sampling = a.sampling
        if sampling == "rings19":
            from btfdist.model.directions import ring_set

            sampling = ring_set([0, 30, 60], [1, 6, 12], name="rings19")
        write_synthetic(raw, material, a.size, sampling, 0, noise=0.01)
        M = as_matrix(open_btf(raw)).compute()
        m, n = M.shape
        C, c = a.clusters, a.cluster_k
        k_equal = equal_storage_rank(m, n, C, c)
        yy, xx = np.meshgrid(np.arange(a.size), np.arange(a.size), indexing="ij")
        cell = max(1, a.size // 4)
        truth = ((yy // cell + 2 * (xx // cell)) % 3).ravel()

        # Warm the workers (imports) so the first timed run is not charged for them.
        btfdist.compress(raw, None, k=4, client=client)

        t = time.perf_counter()
        lp = btfdist.compress(raw, os.path.join(tmp, "lpca.zarr"), k=a.k, method="localpca", clusters=C,
                              cluster_k=c, client=client)
        t_lp = time.perf_counter() - t
        ev = btfdist.evaluate(raw, os.path.join(tmp, "lpca.zarr"), client=client)
        labels = lp["cluster"].values.ravel()
        print(f"btfdist LocalPCA {t_lp:.1f} s", flush=True)
        rows.append(dict(method=f"btfdist LocalPCA (block factorization k={a.k}, then C={C} x c={c})",
                         seconds=t_lp, abrdf_rmse=ev["abrdf_rmse"], stored_floats=stored_floats(m, n, C, c),
                         passes_over_data=lp.attrs["passes_over_data"],
                         passes_over_coordinates=lp.attrs["passes_over_coordinates"],
                         rounds=lp.attrs["clustering_rounds"], timings_s=lp.attrs["timings_s"],
                         ari_vs_material_masks=adjusted_rand_score(truth, labels)))

        t_d, approx_d, fit_d = direct_localpca(M, C, c, 0, 20)
        print(f"direct LocalPCA {t_d:.1f} s", flush=True)
        rows.append(dict(method=f"LocalPCA directly on the full matrix (C={C} x c={c}, float64 dense SVD, 1 process)",
                         seconds=t_d, abrdf_rmse=abrdf_rmse(M, approx_d), stored_floats=stored_floats(m, n, C, c),
                         passes_over_data=fit_d.kmeans_rounds + fit_d.local_rounds + 1,  # rounds + projection
                         rounds={"kmeans": fit_d.kmeans_rounds, "local_pca": fit_d.local_rounds,
                                 "converged": fit_d.converged},
                         ari_vs_material_masks=adjusted_rand_score(truth, np.asarray(fit_d.labels)),
                         ari_vs_btfdist_clusters=adjusted_rand_score(labels, np.asarray(fit_d.labels))))

        rows.append(full_row(btfdist, raw, os.path.join(tmp, "full.zarr"), client, m, n, k_equal))

        t = time.perf_counter()
        M64 = M.astype(np.float64)
        mean = M64.mean(axis=1, keepdims=True)
        u, s, vt = np.linalg.svd(M64 - mean, full_matrices=False)
        approx = mean + (u[:, :k_equal] * s[:k_equal]) @ vt[:k_equal]
        t_svd = time.perf_counter() - t
        rows.append(dict(method=f"exact truncated SVD, full matrix, k={k_equal} (same stored floats; numpy float64)",
                         seconds=t_svd, abrdf_rmse=abrdf_rmse(M, approx), stored_floats=m + k_equal * (m + n + 1),
                         passes_over_data=1))

        for setting in filter(None, a.extra.split(",")):
            C2, c2 = (int(v) for v in setting.split("x"))
            t = time.perf_counter()
            out2 = os.path.join(tmp, f"lpca-{C2}x{c2}.zarr")
            lp2 = btfdist.compress(raw, out2, k=a.k, method="localpca", clusters=C2, cluster_k=c2, client=client)
            t2 = time.perf_counter() - t
            rows.append(dict(method=f"btfdist LocalPCA (block factorization k={a.k}, then C={C2} x c={c2})",
                             seconds=t2, abrdf_rmse=lp2.attrs["error_report"]["abrdf_rmse"],
                             stored_floats=stored_floats(m, n, C2, c2), passes_over_data=4,
                             passes_over_coordinates=lp2.attrs["passes_over_coordinates"],
                             rounds=lp2.attrs["clustering_rounds"], timings_s=lp2.attrs["timings_s"],
                             ari_vs_material_masks=adjusted_rand_score(truth, lp2["cluster"].values.ravel())))
            rows.append(full_row(btfdist, raw, os.path.join(tmp, f"full-{C2}x{c2}.zarr"), client, m, n,
                                 equal_storage_rank(m, n, C2, c2)))

    meta = dict(machine=f"{platform.node()} ({os.cpu_count()} cores, shared with other jobs), CPU only, NumPy",
                data=f"synthetic brick/grass/gravel Mosaic (relief, shadows, 1 % noise), {a.size}x{a.size} texels, "
                     f"{a.sampling}: M is {m} x {n} float32 ({M.nbytes / 1e6:.1f} MB)",
                cluster=f"LocalCluster {a.workers} workers x 1 thread", k=a.k, clusters=C, cluster_k=c,
                k_equal_storage=k_equal, load_average_1min_start_end=[load_start[0], os.getloadavg()[0]],
                command="python jobs/bench_localpca.py " + " ".join(sys.argv[1:]))
    with open(a.out + ".json", "w") as f:
        json.dump({"meta": meta, "rows": rows}, f, indent=2, default=float)
    lines = [f"# LocalPCA: block factorization vs direct vs full matrix at equal storage", "",
             f"{meta['data']}; {meta['machine']}; {meta['cluster']}; 1-minute load average "
             f"{load_start[0]:.1f} at the start, {os.getloadavg()[0]:.1f} at the end (other jobs on the same 2 "
             f"cores: times are comparable within this table only). `{meta['command']}`", "",
             "| method | time (s) | ABRDF RMSE | stored floats | passes over M (+ rounds over V S) | "
             "clusters vs the 3 material masks (ARI) | clusters vs btfdist's (ARI) |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        ari = f"{r['ari_vs_material_masks']:.3f}" if "ari_vs_material_masks" in r else "-"
        agree = f"{r['ari_vs_btfdist_clusters']:.3f}" if "ari_vs_btfdist_clusters" in r else "-"
        passes = str(r["passes_over_data"])
        if "passes_over_coordinates" in r:
            passes += f" (+ {r['passes_over_coordinates']})"
        lines.append(f"| {r['method']} | {r['seconds']:.2f} | {r['abrdf_rmse']:.5f} | {r['stored_floats']} | "
                     f"{passes} | {ari} | {agree} |")
    with open(a.out + ".md", "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
