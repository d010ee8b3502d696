"""HDR data (1e-6 .. 1e6) compressed as it is or as log(x + 1e-5), the mapping Bonn's tools use: the error in
linear radiance for each k (btfdist.bench.tradeoff.hdr_log_effect).

    python jobs/bench_hdr_log.py [--m 600 --n 4000 --ks 2,4,8,16] [--out benchmarks/results/hdr-log-cpu]
"""

import argparse
import json
import os

from btfdist.bench.hdr import hdr_log_effect, hdr_matrix
from btfdist.bench.tradeoff import device_name

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--m", type=int, default=600)
    p.add_argument("--n", type=int, default=4000)
    p.add_argument("--ks", default="2,4,8,16")
    p.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results", "hdr-log-cpu"))
    a = p.parse_args()
    M = hdr_matrix(a.m, a.n)
    rows = hdr_log_effect(M, [int(k) for k in a.ks.split(",")])
    result = dict(device=device_name("numpy"), m=a.m, n=a.n, min=float(M.min()), max=float(M.max()), rows=rows)
    with open(a.out + ".json", "w") as f:
        json.dump(result, f, indent=1, allow_nan=False)
    lines = [f"# HDR data as it is or as log(x + 1e-5): {result['device']}", "",
             f"`python jobs/bench_hdr_log.py`: {a.m} x {a.n} float32, values {M.min():.2g} .. {M.max():.2g} (rank 3 "
             "products of log-uniform factors, 1 % multiplicative noise), 4 blocks, default knobs. Errors in linear "
             "radiance; relative error per value, against max(x, 1e-5).", "",
             "| k | mapping | ABRDF RMSE | median relative error | 99th percentile relative error | seconds |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['k']} | {r['mapping']} | {r['abrdf_rmse']:.4g} | {r['median_relative_error']:.3g} | "
                     f"{r['p99_relative_error']:.3g} | {r['seconds']:.3f} |")
    with open(a.out + ".md", "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
