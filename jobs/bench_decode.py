"""Interpolated decoding speed (issue 21): one million shading points at k = 120 from a 512^2-texel store,
and a 512 x 512 render of a sphere, on the CPU (NumPy) and the GPU (CuPy).

The store: UBO2003 directions (81 views x 81 lights x 3 channels), random U and V (decoding
time does not depend on the values), written with ``write_compressed`` to a Zarr store and opened lazily, so
the cold rows include reading V from the store (and, on the GPU, copying the factors to the device and
compiling CuPy's kernels). Queries: uniform random texture points in [0, 1)^2 and random light and view
directions on the upper hemisphere (every query in its own pair of triangles: the worst case for the CPU's
grouped products), and the lit pixels of a sphere render.

Every row's error is the largest absolute difference, over 2000 of its queries, to a float64 reference
computed here from the factors by the 36-term sum (mesh weights x texel weights x stored values), relative
to the largest reference value. The peer of the NumPy decode is the same decode with the plain per-query
gather (``strategy="gather"``); the peer of the CuPy rows is the NumPy row of the same run.

Run: ``python jobs/bench_decode.py --device numpy --out benchmarks/results/decode-cpu`` (prints the table,
writes ``.json`` and ``.md``); ``--device cupy`` on a GPU machine (``jobs/gpu_session_decode.sh``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np


def machine(xp) -> str:
    load = os.getloadavg()
    cpu = f"{platform.machine()}, {os.cpu_count()} cores, load average {load[0]:.1f} (NumPy {np.__version__})"
    if xp.__name__ != "cupy":
        return cpu
    props = xp.cuda.runtime.getDeviceProperties(xp.cuda.Device().id)
    name = props["name"].decode() if isinstance(props["name"], bytes) else props["name"]
    return f"{name} (CuPy {xp.__version__}); host {cpu}"


def make_store(path: Path, size: int, k: int, seed: int = 0):
    import xarray as xr

    from btfdist.io.compressed import open_compressed, write_compressed
    from btfdist.model.directions import UBO2003

    rng = np.random.default_rng(seed)
    nv = nl = len(UBO2003)
    m, n = nv * nl * 3, size * size
    U = np.linalg.qr(rng.standard_normal((m, k)).astype(np.float32))[0]
    # V: scaled Gaussian noise (nearly orthonormal columns; decoding time does not depend on the values)
    V = rng.standard_normal((n, k)).astype(np.float32) / math.sqrt(n)
    S = np.sort(rng.uniform(1, 100, k))[::-1].astype(np.float32)
    mean = rng.uniform(0.1, 1.0, m).astype(np.float32)
    ds = xr.Dataset(
        {"U": (("view", "light", "channel", "component"), U.reshape(nv, nl, 3, k)), "S": (("component",), S),
         "V": (("y", "x", "component"), V.reshape(size, size, k)),
         "mean": (("view", "light", "channel"), mean.reshape(nv, nl, 3))},
        coords={"view_theta": ("view", UBO2003.theta), "view_phi": ("view", UBO2003.phi),
                "light_theta": ("light", UBO2003.theta), "light_phi": ("light", UBO2003.phi),
                "channel": ["R", "G", "B"], "y": np.arange(size), "x": np.arange(size), "component": np.arange(k)},
        attrs={"raw_attrs": {"cosine_in_data": True}})
    ds = ds.chunk({"y": 64, "x": size, "component": k})
    write_compressed(ds, path, overwrite=True)
    return open_compressed(path)


def queries(n: int, seed: int = 1):
    rng = np.random.default_rng(seed)

    def hemi():
        z = rng.uniform(0, 1, n)
        phi = rng.uniform(-np.pi, np.pi, n)
        s = np.sqrt(1 - z * z)
        return np.stack([s * np.cos(phi), s * np.sin(phi), z], 1)

    return rng.uniform(0, 1, (n, 2)), hemi(), hemi()


def reference(ds, uv, L, V):
    """The 36-term sum in float64 from the stored factors (independent of the samplers' products)."""
    from btfdist.model.mesh import mesh_for
    from btfdist.model.texels import texel_weights

    U = ds["U"].values.astype(np.float64)
    S = ds["S"].values.astype(np.float64)
    mean = ds["mean"].values.astype(np.float64)
    Vs = ds["V"].values.astype(np.float64)
    ny, nx = Vs.shape[:2]
    t, tw = texel_weights(uv, ny, nx)
    vs, vw = mesh_for(ds["view_theta"].values, ds["view_phi"].values).weights(V)
    ls, lw = mesh_for(ds["light_theta"].values, ds["light_phi"].values).weights(L)
    out = np.zeros((uv.shape[0], 3))
    for i in range(4):
        Vt = Vs[t[:, i] // nx, t[:, i] % nx]
        for a in range(3):
            for b in range(3):
                w = tw[:, i] * vw[:, a] * lw[:, b]
                val = mean[vs[:, a], ls[:, b]] + np.einsum("pck,k,pk->pc", U[vs[:, a], ls[:, b]], S, Vt)
                out += w[:, None] * val
    return out


def sync(xp):
    if xp.__name__ == "cupy":
        xp.cuda.Device().synchronize()


def run(device: str, points: int, size: int, k: int, render_size: int, peers: bool, repeats: int):
    from btfdist.model.sampling import decode_at, sampler_for
    from btfdist.viz.render import render

    xp = np
    if device == "cupy":
        import cupy as xp
    tmp = Path(tempfile.mkdtemp(prefix="bench-decode-"))
    t0 = time.perf_counter()
    ds = make_store(tmp / "c.zarr", size, k)
    t_store = time.perf_counter() - t0
    uv, L, V = queries(points)
    check = slice(0, 2000)
    ref = reference(ds, uv[check], L[check], V[check])
    scale = float(np.abs(ref).max())
    store_bytes = sum(f.stat().st_size for f in (tmp / "c.zarr").rglob("*") if f.is_file())
    gathered = points * (4 * k + 9 * 3 * (k + 1)) * 4        # the factor rows the products read (float32)
    host = machine(xp)
    rows = []

    def row(what, seconds, gbytes, err, peer):
        rows.append({"what": what, "device": host, "seconds": seconds, "gb_per_s": gbytes / seconds / 1e9,
                     "rel_error": err, "peer": peer})
        print(f"{what:<58} {seconds:8.3f} s {gbytes / seconds / 1e9:7.2f} GB/s  err {err:.2e}  ({peer})", flush=True)

    def err_of(out):
        out = out.get() if hasattr(out, "get") else out
        return float(np.abs(out[check].astype(np.float64) - ref).max() / scale)

    q = (xp.asarray(uv), xp.asarray(L), xp.asarray(V))
    # cold: a new sampler, V read from the store (and moved to the device)
    sync(xp)
    t = time.perf_counter()
    sampler = sampler_for(ds)
    out = decode_at(sampler, *q)
    sync(xp)
    cold = time.perf_counter() - t
    row(f"decode {points:,} random queries, cold ({device})", cold, store_bytes + gathered, err_of(out),
        "includes reading the store" + (", kernel compilation" if device == "cupy" else ""))
    times = []
    for _ in range(repeats):
        sync(xp)
        t = time.perf_counter()
        out = decode_at(sampler, *q)
        sync(xp)
        times.append(time.perf_counter() - t)
    warm = float(np.median(times))
    target = "target <= 0.5 s on one H100" if device == "cupy" else "target <= 15 s on the 2-core CI machine"
    row(f"decode {points:,} random queries, warm ({device})", warm, gathered, err_of(out), target)
    if peers and device == "numpy":
        import btfdist.model.sampling as sampling

        threads, sampling.THREADS = sampling.THREADS, 1
        t = time.perf_counter()
        out = decode_at(sampler, *q)
        row(f"  the same, one thread ({device})", time.perf_counter() - t, gathered, err_of(out),
            f"the default uses {threads} threads")
        sampling.THREADS = threads
        t = time.perf_counter()
        out = decode_at(sampler, *q, strategy="gather")
        row(f"  peer: per-query gather ({device})", time.perf_counter() - t, gathered, err_of(out),
            "the plain 9-row gather per query")
    if peers and device == "cupy":
        s_np = sampler_for(ds)
        decode_at(s_np, uv[:1000], L[:1000], V[:1000])
        t = time.perf_counter()
        out = decode_at(s_np, uv, L, V)
        row("  peer: NumPy on this machine's host CPU", time.perf_counter() - t, gathered, err_of(out),
            "same queries")
    # a sphere: the lit pixels' queries, decoded and shaded
    for label in ("cold", "warm"):
        sync(xp)
        t = time.perf_counter()
        image = render(sampler, shape="sphere", size=render_size, light=(45, 30), view=(20, -40), xp=xp)
        sync(xp)
        seconds = time.perf_counter() - t
        lit = int((image.hdr.sum(axis=-1) > 0).sum())
        target = "target <= 2 s on the GPU" if device == "cupy" else "CPU"
        row(f"render sphere {render_size}x{render_size} ({lit:,} lit pixels), {label} ({device})", seconds,
            lit * (4 * k + 27 * (k + 1)) * 4, 0.0, target)
    meta = {"points": points, "texels": f"{size}x{size}", "k": k, "directions": "UBO2003 81 x 81, 3 channels",
            "device": host, "store_bytes": store_bytes, "store_seconds_to_write": t_store, "repeats": repeats,
            "error": "max |decode - float64 36-term reference| / max |reference| over 2000 queries"}
    return rows, meta


def write(rows, meta, stem: str) -> str:
    lines = [f"Interpolated decoding, {meta['points']:,} queries, {meta['texels']} texels, k = {meta['k']}, "
             f"{meta['directions']}; machine: {meta['device']}. Error: {meta['error']}.", "",
             "| what | time (s) | GB/s (rows read / time) | rel. error | notes / peer |", "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['what']} | {r['seconds']:.3f} | {r['gb_per_s']:.2f} | {r['rel_error']:.2e} | {r['peer']} |")
    table = "\n".join(lines) + "\n"
    Path(stem).parent.mkdir(parents=True, exist_ok=True)
    Path(stem + ".json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    Path(stem + ".md").write_text(table)
    return table


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", choices=["numpy", "cupy"], default="numpy")
    p.add_argument("--points", type=int, default=1_000_000)
    p.add_argument("--size", type=int, default=512, help="texels per side of the store")
    p.add_argument("-k", type=int, default=120)
    p.add_argument("--render-size", type=int, default=512)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--no-peers", dest="peers", action="store_false")
    p.add_argument("--out", default="benchmarks/results/decode-cpu")
    a = p.parse_args()
    rows, meta = run(a.device, a.points, a.size, a.k, a.render_size, a.peers, a.repeats)
    print(write(rows, meta, a.out))


if __name__ == "__main__":
    main()
