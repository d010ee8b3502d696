"""Side by side on one GPU, no dask needed (CuPy and NumPy only): the pass-1 kernels changed after the
2026-12-25 H200 run (benchmarks/results/gpu-command.md), old form against new, interleaved, medians.

    python jobs/gpu_kernels_ab.py --out $OUT/gpu-kernels-ab      # on the GPU machine
    python jobs/gpu_kernels_ab.py --numpy --cols 4096 --out /tmp/ab  # a dry run here

Rows: the energy of a centred block (sum of squares with a peak per strided 4096-column slab, as before,
against one peak for the array), the s x c basis of X in the EM loop (Householder QR against CholeskyQR2), and
the whole block eigenspace at the defaults (k = 120) for scale.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import time
from pathlib import Path

import numpy as np

from btfdist.linalg import empca


def device_name(xp) -> str:
    if xp is np:
        return "CPU (NumPy)"
    try:
        return subprocess.run(["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"], capture_output=True,
                              text=True, check=True).stdout.strip().splitlines()[0]
    except (OSError, subprocess.CalledProcessError, IndexError):
        return "unknown GPU"


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rows", type=int, default=27075)
    p.add_argument("--cols", type=int, default=65536)
    p.add_argument("-k", type=int, default=120)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--numpy", action="store_true", help="NumPy instead of CuPy (a dry run without a GPU)")
    p.add_argument("--out", required=True)
    a = p.parse_args()
    if a.numpy:
        xp = np
        sync = lambda: None  # noqa: E731
    else:
        import cupy as xp

        sync = xp.cuda.Device().synchronize
    rng = xp.random.RandomState(0)
    block = rng.standard_normal((a.rows, a.cols)).astype(np.float32)
    c = a.k + 20
    x = rng.standard_normal((a.cols, c)) * xp.asarray(np.logspace(0, -3, c))

    def energy_per_slab():
        total = 0
        for j in range(0, block.shape[1], 4096):
            slab = block[:, j:j + 4096]
            total = total + empca._squares(slab, xp, empca.peak_magnitude(slab), axis=None)
        return float(total)

    cases = {
        "energy, a peak per 4096-column slab (before)": energy_per_slab,
        "energy, one peak for the block (after)": lambda: float(empca.sum_of_squares(block)),
        "basis of X, Householder QR (before)": lambda: xp.linalg.qr(x)[0],
        "basis of X, CholeskyQR2 (after)": lambda: empca.orthonormal_basis(x),
        "block eigenspace, defaults (after)": lambda: empca.block_eigenspace(block, a.k, 3, 0, 0, oversample=20,
                                                                             solver="randomized"),
    }
    times = {name: [] for name in cases}
    for name, fn in cases.items():   # warm-up: kernels compiled, pools grown
        fn()
        sync()
    for _ in range(a.repeats):
        for name, fn in cases.items():
            sync()
            t = time.perf_counter()
            fn()
            sync()
            times[name].append(time.perf_counter() - t)
    device = device_name(xp)
    rows = [{"method": name, "seconds": float(np.median(ts)), "all_s": ts, "device": device,
             "shape": [a.rows, a.cols], "k": a.k} for name, ts in times.items()]
    Path(a.out + ".json").write_text(json.dumps(rows, indent=2))
    lines = [f"# Pass-1 kernels before and after, {device}", "",
             f"Block {a.rows} x {a.cols} float32, X {a.cols} x {c} float64; medians of {a.repeats}, interleaved "
             "(`python jobs/gpu_kernels_ab.py`).", "", "| kernel | median s | runs |", "|---|---|---|"]
    lines += [f"| {r['method']} | {r['seconds']:.4f} | {', '.join(f'{t:.4f}' for t in r['all_s'])} |" for r in rows]
    Path(a.out + ".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
