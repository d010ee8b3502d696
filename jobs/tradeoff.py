"""The speed/accuracy sweep as a job: ``btfdist bench tradeoff`` with its config in configs/tradeoff.yaml.

    python jobs/tradeoff.py [--config configs/tradeoff.yaml] [--backend numpy|cupy] [--out PREFIX]

Writes PREFIX.json, .md and .png (default benchmarks/results/tradeoff-cpu, or tradeoff-gpu-<device> on CuPy).
"""

import argparse
import os
import re
import sys

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")

from btfdist.bench.tradeoff import device_name, load_config, run_sweep


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default=os.path.join(ROOT, "configs", "tradeoff.yaml"))
    p.add_argument("--backend", choices=["numpy", "cupy"], default="numpy")
    p.add_argument("--out", default=None)
    a = p.parse_args()
    if a.out is None:
        name = "cpu" if a.backend == "numpy" else "gpu-" + re.sub(r"[^a-z0-9]+", "-", device_name("cupy").lower()).strip("-")
        a.out = os.path.join(ROOT, "benchmarks", "results", f"tradeoff-{name}")
    result = run_sweep(load_config(a.config), a.out, backend=a.backend, command=" ".join(["python", *sys.argv]))
    d = result["default_row"]
    print(f"wrote {a.out}.json/.md/.png; default {result['default']}: {d['seconds']:.3f} s, "
          f"mean excess {d['mean_excess_percent']:.3g} %, Pareto front {d['pareto']}, within 5 % {d['within_5_percent']}")


if __name__ == "__main__":
    main()
