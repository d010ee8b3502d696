"""Benchmark `btfdist compress` (1 and 2 workers) against dask svd_compressed and sklearn IncrementalPCA
on one synthetic Zarr store (CPU).

    python jobs/bench_distributed.py [--size 64 --sampling ubo2003 -k 32]
"""

import argparse
import os
import tempfile


from benchlib.distributed import run, write
from btfdist.synth.materials import write_synthetic

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "benchmarks", "results")


def main():
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--size", type=int, default=64)
    p.add_argument("--sampling", default="ubo2003")
    p.add_argument("--material", default="brick")
    p.add_argument("-k", type=int, default=32)
    p.add_argument("--out", default=os.path.join(RESULTS, "distributed-cpu"))
    a = p.parse_args()
    with tempfile.TemporaryDirectory(dir=os.environ.get("TMPDIR")) as tmp:
        raw = os.path.join(tmp, f"{a.material}-{a.size}-{a.sampling}.zarr")
        write_synthetic(raw, a.material, a.size, a.sampling, 0, noise=0.01)
        rows, meta = run(raw, tmp, a.k)
    print(write(rows, meta, a.out))


if __name__ == "__main__":
    main()
