"""The seed paper's Figures 2 and 3 on the GPU: runtime against m n and against k, from bench_gpu_e2e.py's JSON.

    python jobs/plot_gpu_scaling.py benchmarks/results/gpu-e2e.json benchmarks/results/gpu-scaling.png
"""

import argparse
import json

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def main():
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("json")
    p.add_argument("png")
    a = p.parse_args()
    result = json.load(open(a.json))
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4.2))
    rows = sorted(result["sweep_n"], key=lambda r: r["n"])
    mn = np.array([r["m"] * r["n"] for r in rows], dtype=float)
    sec = np.array([r["seconds"] for r in rows])
    left.plot(mn / 1e9, sec, "o-", label="total")
    left.plot(mn / 1e9, [r["pass1_s"] for r in rows], "s--", label="pass 1 (EM-PCA + merges)")
    left.plot(mn / 1e9, [r["pass2_s"] for r in rows], "^--", label="pass 2 (projection)")
    slope = np.polyfit(mn, sec, 1)
    left.plot(mn / 1e9, np.polyval(slope, mn), ":", color="gray", label=f"linear fit ({slope[0] * 1e9:.3f} s per 1e9)")
    for x, y, r in zip(mn / 1e9, sec, rows):
        left.annotate(f"{y:.2f} s\n{r['bytes'] / 1e9:.1f} GB", (x, y), textcoords="offset points", xytext=(4, 4),
                      fontsize=8)
    left.set(xlabel="m n (1e9 matrix entries)", ylabel="seconds", title=f"runtime against m n (k = {rows[0]['k']})")
    left.legend(fontsize=8)
    rows = sorted(result["sweep_k"], key=lambda r: r["k"])
    ks = [r["k"] for r in rows]
    right.plot(ks, [r["seconds"] for r in rows], "o-", label="total")
    right.plot(ks, [r["pass1_s"] for r in rows], "s--", label="pass 1")
    right.plot(ks, [r["pass2_s"] for r in rows], "^--", label="pass 2")
    for r in rows:
        right.annotate(f"{r['seconds']:.2f}", (r["k"], r["seconds"]), textcoords="offset points", xytext=(3, 4),
                       fontsize=8)
    right.set(xlabel="k (components)", ylabel="seconds", title="runtime against k (512^2 texels, 95^2 directions)")
    right.legend(fontsize=8)
    for ax in (left, right):
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    fig.suptitle(f"btfdist compress --gpu, warm, best of 2; {result['device']}", fontsize=10)
    fig.tight_layout()
    fig.savefig(a.png, dpi=120)


if __name__ == "__main__":
    main()
