"""The speed / accuracy trade of EM-PCA iterations: block_pca time and ABRDF RMSE above the exact truncated
SVD for iters = 1 .. 15, on the in-memory benchmark's matrix (known exact error). block_pca refuses
0 iterations (the random start's span).

    python jobs/bench_iters.py [--device numpy|cupy] [--m 2048 --n 16384 -k 32 --rank 1024 --blocks 4]
"""

import argparse
import json
import math
import os


from benchlib.inmemory import _timed, abrdf_rmse_blocked, device_name, exact_abrdf_rmse, test_matrix
from btfdist.linalg import block_pca

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "benchmarks", "results")


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", choices=["numpy", "cupy"], default="numpy")
    p.add_argument("--m", type=int, default=2048)
    p.add_argument("--n", type=int, default=16384)
    p.add_argument("-k", type=int, default=32)
    p.add_argument("--rank", type=int, default=1024)
    p.add_argument("--blocks", type=int, default=4)
    p.add_argument("--iters", default="1,2,4,8,15")
    p.add_argument("--out", default=None)
    a = p.parse_args()
    if a.device == "cupy":
        import cupy as xp
    else:
        import numpy as xp
    import numpy as np

    M, s, v0 = test_matrix(xp, a.m, a.n, a.rank, np.float32)
    exact = exact_abrdf_rmse(s, v0, a.k, a.m)
    width = math.ceil(a.n / a.blocks)
    rows = []
    for iters in [int(i) for i in a.iters.split(",")]:
        sec, r = _timed(xp, lambda: block_pca(M, a.k, block_cols=width, iters=iters), 3)
        err = abrdf_rmse_blocked(M, r.mean, r.U, r.S, r.V)
        rows.append({"iters": iters, "seconds": sec, "abrdf_rmse": err, "excess_percent": 100 * (err / exact - 1)})
        print(rows[-1], flush=True)
    device = device_name(xp)
    lines = [f"block_pca on {a.m} x {a.n} float32, k = {a.k}, {a.blocks} blocks, spectrum 100/i (rank {a.rank}); "
             f"device: {device}; median of 3 runs. Exact truncated-SVD ABRDF RMSE {exact:.6g}.", "",
             "| EM iterations | time (s) | ABRDF RMSE | above exact (%) |", "|---|---|---|---|"]
    lines += [f"| {r['iters']} | {r['seconds']:.3f} | {r['abrdf_rmse']:.6g} | {r['excess_percent']:.4f} |" for r in rows]
    stem = a.out or os.path.join(RESULTS, f"iters-{a.device}")
    with open(stem + ".json", "w") as f:
        json.dump({"device": device, "exact": exact, "rows": rows, "args": vars(a)}, f, indent=2)
    with open(stem + ".md", "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
