"""What the private local cluster costs (issue 19, item 12): a LocalCluster of 2 single-thread worker processes
started by btfdist.runtime.client.make_client with ``private=True`` (TLS with a throw-away certificate, the
default) and ``private=False`` (plain TCP), alternating in one process: the time to make the certificate, to
start the cluster (workers ready), to compress the 0.3 GB store of jobs/bench_laptop.py on it (k = 32) and to
close it. The compressions must agree bit for bit (TLS changes only the transport).

    python jobs/bench_private_cluster.py                 # 3 rounds, about 2 minutes on a quiet 2-core laptop
    python jobs/bench_private_cluster.py --repeats 5 --out /tmp/private

Writes benchmarks/results/private-cluster-cpu.{json,md} (or --out STEM).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time

import numpy as np

from benchlib.laptop import K, load, machine, make_stores

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "benchmarks", "results")


def one_round(store_path, out_dir, private):
    import xarray as xr

    import btfdist
    from btfdist.runtime.client import close_client, make_client

    before = load()
    t0 = time.perf_counter()
    client = make_client(workers=2, threads_per_worker=1, dashboard=False, local_workers="processes",
                         private=private)
    started = time.perf_counter() - t0
    assert client.scheduler.address.startswith("tls://" if private else "tcp://"), client.scheduler.address
    out = os.path.join(out_dir, f"{'private' if private else 'plain'}-{time.monotonic_ns()}.zarr")
    t1 = time.perf_counter()
    btfdist.compress(store_path, out, k=K, client=client, checkpoint=False)
    compressed = time.perf_counter() - t1
    t2 = time.perf_counter()
    close_client(client)
    closed = time.perf_counter() - t2
    s = xr.open_zarr(out, consolidated=False)["S"].values
    return {"private": private, "start_s": started, "compress_s": compressed, "close_s": closed,
            "load_before": before, "load_after": load()}, s


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--workdir", default=os.path.join(tempfile.gettempdir(), "btfdist-laptop"))
    parser.add_argument("--out", default=os.path.join(RESULTS, "private-cluster-cpu"))
    args = parser.parse_args(argv)

    from distributed.security import Security

    certificate = []
    for _ in range(5):
        t = time.perf_counter()
        Security.temporary()
        certificate.append(time.perf_counter() - t)
    store = make_stores(args.workdir, ["0.3GB"])[0]
    rows, spectra = [], {}
    with tempfile.TemporaryDirectory(dir=args.workdir) as out_dir:
        for _ in range(args.repeats):
            for private in (True, False):
                row, s = one_round(store.path, out_dir, private)
                rows.append(row)
                spectra.setdefault(private, []).append(s)
                print(f"private={private}: start {row['start_s']:.2f} s, compress {row['compress_s']:.2f} s, "
                      f"close {row['close_s']:.2f} s", file=sys.stderr)
    identical = all(np.array_equal(a, spectra[True][0]) for group in spectra.values() for a in group)

    def med(private, key):
        return statistics.median(r[key] for r in rows if r["private"] is private)

    result = {"machine": machine(), "store": store.name, "bytes": store.nbytes, "k": K, "repeats": args.repeats,
              "certificate_s": statistics.median(certificate), "identical_spectra": identical, "rows": rows}
    lines = ["# The private local cluster's cost (TLS with a throw-away certificate against plain TCP)", "",
             f"Machine: {result['machine']}. Store {store.name} ({store.nbytes / 1e9:.2f} GB), k = {K}, "
             f"2 worker processes of 1 thread, median of {args.repeats} alternating rounds; "
             f"`python jobs/bench_private_cluster.py`.", "",
             "| cluster | start (s) | compress (s) | close (s) |", "|---|---|---|---|"]
    for private, name in ((True, "private (TLS, default)"), (False, "plain TCP (--no-private)")):
        lines.append(f"| {name} | {med(private, 'start_s'):.2f} | {med(private, 'compress_s'):.2f} | "
                     f"{med(private, 'close_s'):.2f} |")
    lines += ["", f"Making the certificate (RSA 2048, in memory): {result['certificate_s'] * 1000:.0f} ms. "
                  f"Singular values of every run bit-identical: {identical}.", ""]
    with open(args.out + ".json", "w") as f:
        json.dump(result, f, indent=1)
    with open(args.out + ".md", "w") as f:
        f.write("\n".join(lines))
    print("\n".join(lines))
    return 0 if identical else 1


if __name__ == "__main__":
    sys.exit(main())
