"""The laptop path (issue 20): btfdist default, --preset fast and exact against dask svd_compressed (q = 1, 2,
4) on LocalClusters of 2 single-thread worker processes (one each, up together, their rows alternated repeat
by repeat; btfdist's default and fast also with the
result left in memory, out=None, as the peer leaves its own), an in-process client, the `btfdist compress`
command as a whole process, and scikit-learn randomized_svd and IncrementalPCA, on three stores (0.3 GB,
1.3 GB and 2.4 GB, the last with 2 workers of 300 MiB: four times their memory); every row with its time,
GB/s, error above the exact rank-32 fit and the machine's load before and after. Then a stage-by-stage
profile of the default run on the 0.3 GB store.

    python jobs/bench_laptop.py                      # everything (about 30-40 minutes on a quiet 2-core laptop)
    python jobs/bench_laptop.py --stores 0.3GB --repeats 2
    python jobs/bench_laptop.py --stores 2.4GB-out-of-core --update --no-profile   # rerun one store's rows
    python jobs/bench_laptop.py --stores tiny --repeats 1 --out /tmp/t --profile-out /tmp/tp   # smoke test

Stores and exact references are made once in --workdir (default $TMPDIR/btfdist-laptop) and reused.
Writes benchmarks/results/laptop-cpu.{json,md} and laptop-profile.{json,md} (or --out STEM).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from dataclasses import asdict

from benchlib.laptop import IN_MEMORY_RESULT, K, exact_reference, load, machine, make_stores, profile, run

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "benchmarks", "results")
ALL = ("0.3GB", "1.3GB", "2.4GB-out-of-core")
KNOWN = ALL + ("tiny",)   # --stores tiny: a smoke test of the script


def _median(rows, store, method, where=None):
    picked = [r for r in rows if r.store == store and r.method == method and (where is None or r.where == where)
              and not r.note.startswith("failed")]
    if not picked:
        return None
    return {"seconds": statistics.median(r.seconds for r in picked),
            "excess": statistics.median(r.excess_percent for r in picked)}


def targets(rows, stores) -> list[str]:
    """The issue's targets, checked on the medians of the repeats: met or not, with the numbers."""
    lines = []
    for store in stores:
        s = store.name
        peer = _median(rows, s, "dask svd_compressed q=2")
        if peer is None:
            failed = [r.note for r in rows if r.store == s and r.method == "dask svd_compressed q=2"]
            if failed:
                lines.append(f"- {s}: no ratio to svd_compressed q=2: the peer did not run here ({failed[0]})")
            continue
        where = [r.where for r in rows if r.store == s and r.method == "btfdist default"][0]
        default = _median(rows, s, "btfdist default", where)
        fast = _median(rows, s, "btfdist --preset fast", where)
        tenth = max(peer["excess"], 0) / 10

        def verdict(ok):
            return "met" if ok else "NOT met"

        lines.append(f"- {s}: default {default['seconds']:.2f} s at {default['excess']:+.3f} % against svd_compressed "
                     f"q=2 {peer['seconds']:.2f} s at {peer['excess']:+.3f} %: time ratio "
                     f"{default['seconds'] / peer['seconds']:.2f} (target <= 1), error {default['excess']:+.3f} % "
                     f"(target <= {tenth:.3f} %): {verdict(default['seconds'] <= peer['seconds'] and default['excess'] <= tenth)}")
        lines.append(f"- {s}: --preset fast {fast['seconds']:.2f} s at {fast['excess']:+.3f} %: time ratio "
                     f"{fast['seconds'] / peer['seconds']:.2f} (target <= 0.6), error target <= {peer['excess']:+.3f} %: "
                     f"{verdict(fast['seconds'] <= 0.6 * peer['seconds'] and fast['excess'] <= peer['excess'])}")
        # The same two targets with btfdist's factors left in memory, where the peer leaves its own.
        d_mem = _median(rows, s, IN_MEMORY_RESULT["btfdist default"], where)
        f_mem = _median(rows, s, IN_MEMORY_RESULT["btfdist --preset fast"], where)
        if d_mem and f_mem:
            lines.append(f"- {s}: result in memory, as the peer's: default {d_mem['seconds']:.2f} s at "
                         f"{d_mem['excess']:+.3f} % (time ratio {d_mem['seconds'] / peer['seconds']:.2f}, target <= 1 "
                         f"at <= {tenth:.3f} %): "
                         f"{verdict(d_mem['seconds'] <= peer['seconds'] and d_mem['excess'] <= tenth)}; --preset fast "
                         f"{f_mem['seconds']:.2f} s at {f_mem['excess']:+.3f} % (time ratio "
                         f"{f_mem['seconds'] / peer['seconds']:.2f}, target <= 0.6): "
                         f"{verdict(f_mem['seconds'] <= 0.6 * peer['seconds'] and f_mem['excess'] <= peer['excess'])}")
        cli = _median(rows, s, "btfdist compress (CLI, whole process)")
        if cli:
            api = min(default["seconds"], (_median(rows, s, "btfdist default",
                                                   next((r.where for r in rows if r.store == s and
                                                         r.where.startswith("in-process")), where)) or default)["seconds"])
            lines.append(f"- {s}: the command {cli['seconds']:.2f} s against the API's {api:.2f} s (its best cluster): "
                         f"+{cli['seconds'] - api:.2f} s (target <= +2 s): {verdict(cli['seconds'] <= api + 2)}")
        inproc = [r.where for r in rows if r.store == s and r.where.startswith("in-process")]
        if inproc:
            ip = _median(rows, s, "btfdist default", inproc[0])
            lines.append(f"- {s}: in-process client {ip['seconds']:.2f} s against the process cluster's "
                         f"{default['seconds']:.2f} s: ratio {ip['seconds'] / default['seconds']:.2f} (target <= 1.2): "
                         f"{verdict(ip['seconds'] <= 1.2 * default['seconds'])}")
        rs = _median(rows, s, "sklearn randomized_svd n_iter=4")
        presets = {name: _median(rows, s, name) for name in IN_MEMORY_PRESETS}
        for name, bp in presets.items():
            if rs and bp:
                lines.append(f"- {s}: {name} in memory {bp['seconds']:.2f} s at {bp['excess']:+.3f} % against "
                             f"randomized_svd n_iter=4 {rs['seconds']:.2f} s at {rs['excess']:+.3f} %: ratio "
                             f"{bp['seconds'] / rs['seconds']:.2f} (target <= 2 at no more error): "
                             f"{verdict(bp['seconds'] <= 2 * rs['seconds'] and bp['excess'] <= rs['excess'] + EQUAL_ERROR)}")
        if rs and any(presets.values()):
            # "At equal error": the fastest preset whose error is the peer's or less, the comparison a user makes.
            equal = sorted((bp["seconds"], name) for name, bp in presets.items()
                           if bp and bp["excess"] <= rs["excess"] + EQUAL_ERROR)
            if equal:
                sec, name = equal[0]
                lines.append(f"- {s}: block_pca at randomized_svd n_iter=4's error or less: {name}, {sec:.2f} s, "
                             f"ratio {sec / rs['seconds']:.2f} (target <= 2): {verdict(sec <= 2 * rs['seconds'])}")
            else:
                lines.append(f"- {s}: no block_pca preset reached randomized_svd n_iter=4's error "
                             f"({rs['excess']:+.3f} %): NOT met")
    return lines


#: The in-memory presets compared with scikit-learn's randomized_svd.
IN_MEMORY_PRESETS = ("block_pca fast", "block_pca default", "block_pca exact")
#: Percentage points of error excess that count as equal (the excess's own rounding in the tables is 0.001).
EQUAL_ERROR = 0.005


def write_main(rows, exact, stores, meta, stem):
    lines = [f"# The laptop path: btfdist on a NumPy LocalCluster against its peers (k = {K})", "",
             f"Command: `{meta['command']}`. Machine: {meta['machine']}. Started {meta['started']}, "
             f"{meta['minutes']:.1f} minutes; load average (1 min) over the rows: {meta['load_min']:.1f} to "
             f"{meta['load_max']:.1f} (median {meta['load_median']:.1f}) on {meta['cores']} cores.", "",
             "Stores (exact rank-k fit's ABRDF RMSE, and how it was computed):", ""]
    for s in stores:
        e = exact[s.name]
        lines.append(f"- {s.name}: {s.m} x {s.n} float32, {s.nbytes / 1e9:.2f} GB"
                     + (f", workers of {s.worker_memory} each" if s.worker_memory else "")
                     + f"; exact {e['abrdf_rmse']:.6g} ({e['how']})")
    lines += ["", "Targets (medians of the repeats):", "", *targets(rows, stores), "",
              "| store | method | where | rep | time s | CPU s | passes | GB/s | ABRDF RMSE | above exact % | "
              "load before/after | note |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r.store} | {r.method} | {r.where} | {r.repeat} | {r.seconds:.2f} | {r.cpu_seconds:.1f} | "
                     f"{r.passes} | "
                     f"{r.gb_per_s:.3f} | {r.abrdf_rmse:.6g} | {r.excess_percent:+.4f} | {r.load_before:.1f} / "
                     f"{r.load_after:.1f} | {r.note} |")
    text = "\n".join(lines) + "\n"
    with open(stem + ".json", "w") as f:
        json.dump({"meta": meta, "exact": exact, "rows": [asdict(r) for r in rows],
                   "targets": targets(rows, stores)}, f, indent=2, default=str)
    with open(stem + ".md", "w") as f:
        f.write(text)
    return text


def write_profile(tables, meta, stem):
    lines = ["# Stage-by-stage profile of `btfdist.compress` (default options, k = 32)", "",
             f"Machine: {meta['machine']}. Stage seconds are summed over the workers' tasks (on the process cluster "
             "the client's own stages are added; in-process they are in the one table), timed with "
             "`btfdist.profiling` after a warm-up run; BLAS threads are asked of threadpoolctl inside the task.", ""]
    for t in tables:
        lines += [f"## {t['store']}, {t['cluster']}: {t['wall_s']:.2f} s wall (load {t['load_before']:.1f} / "
                  f"{t['load_after']:.1f}); attrs timings {json.dumps({k: round(v, 2) for k, v in t['timings_s'].items() if v})}",
                  "", "| stage | seconds | count | BLAS threads |", "|---|---|---|---|"]
        for name, s in sorted(t["stages"].items(), key=lambda kv: -kv[1]["seconds"]):
            lines.append(f"| {name} | {s['seconds']:.3f} | {s['count']} | {s.get('blas_threads', '')} |")
        lines.append("")
    text = "\n".join(lines)
    with open(stem + ".json", "w") as f:
        json.dump({"meta": meta, "profiles": tables}, f, indent=2, default=str)
    with open(stem + ".md", "w") as f:
        f.write(text)
    return text


def _merge_earlier(path, rows, exact, rerun, this_run, skipped=()):
    """The rows and exact fits of the stores not rerun (and the skipped methods' rows of those rerun), from an
    earlier run's JSON, with this run's."""
    from benchlib.laptop import Row, Store

    with open(path) as f:
        old = json.load(f)
    order = {name: i for i, name in enumerate(KNOWN)}
    kept = [Row(**r) for r in old["rows"] if r["store"] not in rerun or r["method"] in skipped]
    rows = sorted(kept + rows, key=lambda r: order.get(r.store, len(order)))   # stable: each store's own order
    exact = {**{k: v for k, v in old["exact"].items() if k not in rerun}, **exact}
    stores = [Store(name, "", e["m"], e["n"], int(round(e["gb"] * 1e9)), e.get("worker_memory"))
              for name, e in sorted(exact.items(), key=lambda kv: order.get(kv[0], len(order)))]
    earlier = old["meta"].get("runs") or [{k: old["meta"][k] for k in ("command", "started", "minutes")}
                                          | {"stores": sorted({r.store for r in kept})}]
    # An earlier run stays named while rows of it stay: its stores not rerun, or the methods skipped now.
    earlier = [r | {"stores": [s if s not in rerun else f"{s} ({', '.join(skipped)} only)"
                               for s in r["stores"] if s not in rerun or skipped]} for r in earlier]
    return rows, exact, stores, [r for r in earlier if r["stores"]] + [this_run]


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--stores", default=",".join(ALL), help=f"comma-separated, of {', '.join(ALL)}")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--workdir", default=os.path.join(os.environ.get("TMPDIR", tempfile.gettempdir()), "btfdist-laptop"))
    p.add_argument("--out", default=os.path.join(RESULTS, "laptop-cpu"))
    p.add_argument("--profile-out", default=os.path.join(RESULTS, "laptop-profile"))
    p.add_argument("--no-profile", action="store_true")
    p.add_argument("--skip", default="", help="comma-separated methods not to run (with --update their earlier "
                                             "rows are kept), e.g. 'sklearn IncrementalPCA'")
    p.add_argument("--update", action="store_true",
                   help="rerun only --stores: the rows of the other stores are kept from the existing --out JSON "
                        "(each row's run is named in the table's meta)")
    a = p.parse_args()
    which = [s.strip() for s in a.stores.split(",") if s.strip()]
    unknown = [s for s in which if s not in KNOWN]
    if unknown:
        p.error(f"unknown stores {unknown}; known: {', '.join(KNOWN)}")
    started, t0 = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), time.perf_counter()
    stores = make_stores(a.workdir, which)
    measured = stores   # --update adds the earlier stores' records below; the profile runs on a store made here
    for s in stores:
        exact_reference(s)
    skip = tuple(m.strip() for m in a.skip.split(",") if m.strip())
    rows, exact = run(stores, a.workdir, a.repeats, log=lambda line: print(line, flush=True), skip=skip)
    this_run = {"command": "python jobs/bench_laptop.py " + " ".join(sys.argv[1:]), "stores": which,
                "started": started, "minutes": round((time.perf_counter() - t0) / 60, 1)}
    runs = [this_run]
    if a.update and os.path.exists(a.out + ".json"):
        rows, exact, stores, runs = _merge_earlier(a.out + ".json", rows, exact, which, this_run, skip)
    loads = [r.load_before for r in rows] + [r.load_after for r in rows]
    meta = {"command": "; ".join(r["command"] for r in runs), "machine": machine(),
            "cores": len(os.sched_getaffinity(0)), "started": ", ".join(r["started"] for r in runs),
            "minutes": sum(r["minutes"] for r in runs), "runs": runs,
            "load_min": min(loads), "load_max": max(loads), "load_median": statistics.median(loads),
            "repeats": a.repeats}
    print(write_main(rows, exact, stores, meta, a.out))
    if not a.no_profile:
        tables = profile(measured[0], a.workdir, log=lambda line: print(line, flush=True))
        print(write_profile(tables, {**meta, "load_now": load()}, a.profile_out))


if __name__ == "__main__":
    main()
