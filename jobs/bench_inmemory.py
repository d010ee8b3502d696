"""Benchmark in-memory block_pca against NumPy, scikit-learn (CPU) or torch (GPU) on one matrix.

    python jobs/bench_inmemory.py                  # CPU, NumPy: 2048 x 16384, k = 32
    python jobs/bench_inmemory.py --quick          # a few seconds
    python jobs/bench_inmemory.py --device cupy    # GPU: 27075 x 65536 float32 (6.6 GiB), k = 120
"""

import argparse
import os


from benchlib.inmemory import run, write

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "benchmarks", "results")


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", choices=["numpy", "cupy"], default="numpy")
    p.add_argument("--m", type=int)
    p.add_argument("--n", type=int)
    p.add_argument("-k", type=int)
    p.add_argument("--rank", type=int, help="rank of the test matrix (> k)")
    p.add_argument("--blocks", default=None, help="comma-separated block counts for block_pca")
    p.add_argument("--peers", default=None, help="comma-separated peers (see jobs/benchlib/inmemory.py PEERS)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--quick", action="store_true", help="a small matrix, for a smoke run")
    p.add_argument("--out", default=None, help="output stem (default benchmarks/results/inmemory-<device>)")
    a = p.parse_args()
    if a.device == "cupy":
        import cupy as xp
        defaults = dict(m=27075, n=65536, k=120, rank=1500, blocks="1,4", peers="torch.svd_lowrank(niter=2)")
    else:
        import numpy as xp
        defaults = dict(m=2048, n=16384, k=32, rank=1024, blocks="1,4",
                        peers="numpy.linalg.svd,sklearn PCA(randomized),sklearn IncrementalPCA")
        if a.quick:
            defaults.update(m=256, n=2048, k=16, rank=200, peers="sklearn PCA(randomized)")
    for key, value in defaults.items():
        if getattr(a, key) is None:
            setattr(a, key, value)
    rows, meta = run(xp, a.m, a.n, a.k, a.rank, [int(b) for b in a.blocks.split(",")],
                     [s for s in a.peers.split(",") if s], repeats=a.repeats)
    stem = a.out or os.path.join(RESULTS, f"inmemory-{a.device}" + ("-quick" if a.quick else ""))
    os.makedirs(os.path.dirname(os.path.abspath(stem)), exist_ok=True)
    print(write(rows, meta, stem))


if __name__ == "__main__":
    main()
