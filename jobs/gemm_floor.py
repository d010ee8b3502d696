"""The floor of block_pca on a GPU: time one m x s x k float32 product (the unit EM-PCA repeats 2*iters+2
times) and the card's copy bandwidth, so a block_pca time can be read against them.

    python jobs/gemm_floor.py [--m 27075 --n 65536 -k 120]
"""

import argparse
import json

import cupy as cp


def timed(fn, repeats=10):
    fn()
    cp.cuda.Device().synchronize()
    start = cp.cuda.Event()
    stop = cp.cuda.Event()
    start.record()
    for _ in range(repeats):
        fn()
    stop.record()
    stop.synchronize()
    return cp.cuda.get_elapsed_time(start, stop) / 1e3 / repeats


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--m", type=int, default=27075)
    p.add_argument("--n", type=int, default=65536)
    p.add_argument("-k", type=int, default=120)
    a = p.parse_args()
    rng = cp.random.default_rng(0)
    A = rng.standard_normal((a.m, a.n), dtype=cp.float32)
    Q = rng.standard_normal((a.m, a.k), dtype=cp.float32)
    X = rng.standard_normal((a.n, a.k), dtype=cp.float32)
    flops = 2.0 * a.m * a.n * a.k
    t_et = timed(lambda: Q.T @ A)
    t_m = timed(lambda: A @ X)
    B = cp.empty_like(A)
    t_copy = timed(lambda: cp.copyto(B, A))
    qx = cp.asarray(X, dtype=cp.float64)
    t_qr_s = timed(lambda: cp.linalg.qr(qx), 5)
    t_qr_m = timed(lambda: cp.linalg.qr(cp.asarray(Q, dtype=cp.float64)), 5)
    out = {
        "Q^T A (k x m x n) s": t_et, "Q^T A TFLOP/s": flops / t_et / 1e12,
        "A X (m x n x k) s": t_m, "A X TFLOP/s": flops / t_m / 1e12,
        "copy GB/s (read+write)": 2 * A.nbytes / t_copy / 1e9,
        f"qr float64 {a.n}x{a.k} s": t_qr_s, f"qr float64 {a.m}x{a.k} s": t_qr_m,
    }
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
