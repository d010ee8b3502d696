"""Random-access decoding with interpolation (issue 21): the direction mesh, the texel weights, decoding of
every kind against exact references, bad queries, and the compressed-domain operations.

References are computed here from the factors in float64 (never from what the code under test returns);
tolerances come from the math: ``eps * (number of terms) * (size of the terms)`` for products, the
second-order Taylor bound of linear interpolation for the Lambertian sphere, the Lipschitz bound of a
piecewise-linear function for continuity.
"""

from __future__ import annotations

import math

import dask.array as da
import numpy as np
import pytest

from _reference import random_orthonormal, tol
from btfdist.errors import BTFFormatError, QueryError
from btfdist.model import derive
from btfdist.model.compressed import build_compressed
from btfdist.model.directions import UBO2003, UBO2014, DirectionSet, to_vectors
from btfdist.model.layout import make_dataset
from btfdist.model.localpca import localpca_dataset
from btfdist.model.mesh import mesh_for
from btfdist.model.percolor import per_channel_dataset
from btfdist.model.sampling import decode_at, sampler_for, texel_weights

SMALL = DirectionSet([0, 30, 30, 30, 60, 60, 60, 60], [0, 0, 120, 240, 45, 135, 225, 315], "small-8")
SETS = {"ubo2003": UBO2003, "ubo2014": UBO2014, "small-8": SMALL}


def hemisphere(rng, n, max_theta=90.0):
    """Random unit vectors with theta in [0, max_theta] (uniform in cos theta)."""
    z = rng.uniform(math.cos(math.radians(max_theta)), 1.0, n)
    phi = rng.uniform(-math.pi, math.pi, n)
    s = np.sqrt(1 - z * z)
    return np.stack([s * np.cos(phi), s * np.sin(phi), z], axis=1)


# --------------------------------------------------------------------------------------------------------
# the direction mesh


@pytest.mark.parametrize("name", SETS)
def test_weights_at_sampled_directions_are_one_hot(name):
    dirs = SETS[name]
    mesh = mesh_for(dirs.theta, dirs.phi)
    samples, w = mesh.weights(dirs.vectors())
    dense = mesh.dense_weights(dirs.vectors())
    assert np.array_equal(dense, np.eye(len(dirs)))        # exactly: 1 on the sample, 0 elsewhere
    assert np.all(w.sum(axis=1) == 1.0)


@pytest.mark.parametrize("name", SETS)
def test_weights_are_barycentric_everywhere_on_the_hemisphere(name, rng):
    dirs = SETS[name]
    mesh = mesh_for(dirs.theta, dirs.phi)
    q = hemisphere(rng, 20000)
    q[:50, 2] = 0.0                                               # on the horizon itself
    q[:50, :2] /= np.linalg.norm(q[:50, :2], axis=1, keepdims=True)
    tri, w = mesh.locate(q)
    assert np.all(w >= 0) and np.allclose(w.sum(axis=1), 1.0, rtol=0, atol=tol(np.float64, 8))
    # they are the barycentric coordinates of the query's parabolic point: sum_i w_i x_i = q
    vertices = mesh.points[mesh.triangles[tri]]
    p = q[:, :2] / (1 + q[:, 2:3])
    assert np.abs(np.einsum("pi,pij->pj", w, vertices) - p).max() <= tol(np.float64, 64)


@pytest.mark.parametrize("name", ["ubo2003", "small-8"])
def test_weights_vary_continuously(name):
    """Along fine paths the dense weights move by at most 3 L |dq| (L the largest gradient of a barycentric
    coordinate over the mesh's triangles; a sample's dense weight sums at most 3 vertex weights)."""
    dirs = SETS[name]
    mesh = mesh_for(dirs.theta, dirs.phi)
    inv = mesh.inverse[:-1].reshape(-1, 2, 2)
    grads = np.concatenate([inv, -inv.sum(axis=1, keepdims=True)], axis=1)   # rows: grad of w_b, w_c, w_a
    L = np.linalg.norm(grads, axis=2).max()
    phi = np.linspace(-180, 180, 20001)
    paths = [to_vectors(np.full_like(phi, t), phi) for t in (7.0, 40.0, 71.0, 88.0)]
    theta = np.linspace(0, 90, 20001)
    paths += [to_vectors(theta, np.full_like(theta, p)) for p in (3.0, 100.0, -150.0)]
    for path in paths:
        w = mesh.dense_weights(path)
        q = path[:, :2] / (1 + path[:, 2:3])
        dq = np.linalg.norm(np.diff(q, axis=0), axis=1)
        jump = np.abs(np.diff(w, axis=0)).max(axis=1)
        assert np.all(jump <= 3 * L * dq + 1e-9), (jump - 3 * L * dq).max()


def test_ring_points_take_the_nearest_sample():
    mesh = mesh_for(UBO2003.theta, UBO2003.phi)
    ring = mesh.points[mesh.n_samples:]
    horizon = np.concatenate([ring / np.linalg.norm(ring, axis=1, keepdims=True), np.zeros((len(ring), 1))], 1)
    angles = horizon @ UBO2003.vectors().T
    assert np.array_equal(mesh.source[mesh.n_samples:], np.argmax(angles, axis=1))
    assert np.all(UBO2003.theta[mesh.source[mesh.n_samples:]] == 75.0)    # the outermost ring


# --------------------------------------------------------------------------------------------------------
# texel weights


def test_texel_weights_one_hot_at_centres_and_wrap(rng):
    ny, nx = 5, 7
    yy, xx = np.meshgrid(np.arange(ny), np.arange(nx), indexing="ij")
    uv = np.stack([(xx.ravel() + 0.5) / nx, (yy.ravel() + 0.5) / ny], axis=1)
    t, w = texel_weights(uv, ny, nx)
    assert np.array_equal(w, np.tile([1.0, 0, 0, 0], (ny * nx, 1)))
    assert np.array_equal(t[:, 0], yy.ravel() * nx + xx.ravel())
    uv = rng.uniform(0, 1, (1000, 2))
    for shift in ([1.0, 0.0], [-2.0, 3.0]):                      # tiling: a whole period changes nothing
        t2, w2 = texel_weights(uv + shift, ny, nx)
        t1, w1 = texel_weights(uv, ny, nx)
        dense1, dense2 = np.zeros((1000, ny * nx)), np.zeros((1000, ny * nx))
        np.add.at(dense1, (np.arange(1000)[:, None], t1), w1)
        np.add.at(dense2, (np.arange(1000)[:, None], t2), w2)
        assert np.abs(dense1 - dense2).max() <= 1e-12


def test_bilinear_weights_reproduce_linear_functions(rng):
    """Inside the texel grid (no wrap), sum_t w_t f(texel_t) = f(uv) for f affine in the texel coordinates."""
    ny, nx = 6, 9
    uv = np.stack([rng.uniform(0.5 / nx, (nx - 0.5) / nx, 500), rng.uniform(0.5 / ny, (ny - 0.5) / ny, 500)], 1)
    t, w = texel_weights(uv, ny, nx)
    f = lambda y, x: 2.0 + 3.0 * x - 1.5 * y   # noqa: E731
    got = (w * f(t // nx, t % nx)).sum(axis=1)
    assert np.abs(got - f(uv[:, 1] * ny - 0.5, uv[:, 0] * nx - 0.5)).max() <= tol(np.float64, 64, 30)


def test_clamp_address_mode(rng):
    t, w = texel_weights(np.array([[-0.3, 0.25], [1.7, 0.25]]), 2, 4, "clamp")
    assert t[0, 0] % 4 == 0 and w[0, 0] == 1.0 and t[1, 0] % 4 == 3 and w[1, 0] == 1.0
    with pytest.raises(ValueError, match="address"):
        texel_weights(np.zeros((1, 2)), 2, 2, "mirror")


# --------------------------------------------------------------------------------------------------------
# stores of every kind, with exact float64 references


def _raw(rng, ny=6, nx=5, dirs=UBO2003, rank=4, channels=("R", "G", "B")):
    nv = nl = len(dirs)
    C = len(channels)
    M = rng.standard_normal((nv * nl * C, rank)) @ rng.standard_normal((rank, ny * nx)) + 2.0
    M += 1e-3 * rng.standard_normal(M.shape)
    return M, make_dataset(M.reshape(nv, nl, C, ny, nx).astype(np.float32), dirs.theta, dirs.phi, dirs.theta,
                           dirs.phi, list(channels), cosine_in_data=True)


def pca_store(rng, ny=6, nx=5, k=5, dirs=UBO2003, dtype=np.float64):
    M, raw = _raw(rng, ny, nx, dirs)
    mean = M.mean(axis=1)
    u, s, vt = np.linalg.svd(M - mean[:, None], full_matrices=False)
    return build_compressed(raw, u[:, :k], s[:k], vt[:k].T.reshape(ny, nx, k), mean, dtype,
                            {"raw_attrs": dict(raw.attrs)})


def localpca_store(rng, ny=6, nx=5, clusters=3, c=3, dirs=UBO2003, labels=None):
    nv = nl = len(dirs)
    m = nv * nl * 3
    bases = np.stack([random_orthonormal(rng, m, c) for _ in range(clusters)])
    means = rng.uniform(0.5, 1.5, (clusters, m))
    if labels is None:
        labels = rng.integers(0, clusters, (ny, nx))
    weights = rng.standard_normal((ny, nx, c))
    _, raw = _raw(rng, ny, nx, dirs)
    counts = np.bincount(labels.ravel(), minlength=clusters)
    return localpca_dataset(raw, means, bases, rng.uniform(1, 2, (clusters, c)), counts, weights, labels,
                            means.mean(axis=0), (nv, nl, 3), np.float64, {"raw_attrs": dict(raw.attrs)})


def per_channel_store(rng, ny=6, nx=5, ranks=(4, 2, 1), dirs=UBO2003):
    parts = {}
    for name, k in zip(("Y", "Co", "Cg"), ranks):
        M, raw = _raw(rng, ny, nx, dirs, channels=(name,))
        mean = M.mean(axis=1)
        u, s, vt = np.linalg.svd(M - mean[:, None], full_matrices=False)
        parts[name] = build_compressed(raw, u[:, :k], s[:k], vt[:k].T.reshape(ny, nx, k), mean, np.float64, {})
    return per_channel_dataset(parts, "ycocg", {"raw_attrs": {"cosine_in_data": True}})


def reference_values(ds, iv, il, iy, ix):
    """``btf[iv, il, :, iy, ix]`` of the model, float64, straight from the factors (per query)."""
    if "cluster" in ds:
        lab = ds["cluster"].values[iy, ix]
        U = ds["cluster_U"].values[lab, iv, il]                   # (P, C, c)
        return ds["cluster_mean"].values[lab, iv, il] + np.einsum("pck,pk->pc", U, ds["weights"].values[iy, ix])
    if "U" not in ds:
        to_rgb = np.asarray(ds.attrs["to_rgb"])
        chans = []
        for name in ds.attrs["color_channels"]:
            U, S, V = (ds[f"{v}_{name}"].values for v in ("U", "S", "V"))
            chans.append(ds[f"mean_{name}"].values[iv, il] + np.einsum("pk,k,pk->p", U[iv, il], S, V[iy, ix]))
        return np.stack(chans, axis=1) @ to_rgb.T
    U, S, V, mean = (ds[v].values for v in ("U", "S", "V", "mean"))
    return mean[iv, il] + np.einsum("pck,k,pk->pc", U[iv, il], S, V[iy, ix])


STORES = {"pca": pca_store, "localpca": localpca_store, "per-channel": per_channel_store}


@pytest.mark.parametrize("kind", STORES)
@pytest.mark.parametrize("strategy", ["grouped", "gather"])
def test_decode_at_samples_and_texel_centres_is_the_model(kind, strategy, rng):
    ds = STORES[kind](rng)
    ny, nx = 6, 5
    P = 400
    iv, il = rng.integers(0, 81, P), rng.integers(0, 81, P)
    iy, ix = rng.integers(0, ny, P), rng.integers(0, nx, P)
    uv = np.stack([(ix + 0.5) / nx, (iy + 0.5) / ny], axis=1)
    got = decode_at(ds, uv, UBO2003.vectors()[il], UBO2003.vectors()[iv], dtype=np.float64, strategy=strategy)
    ref = reference_values(ds, iv, il, iy, ix)
    assert got.shape == (P, 3)
    # the same sum of k + 1 float64 products of O(|terms|): rounding only
    assert np.abs(got - ref).max() <= tol(np.float64, 64 * 16, np.abs(ref).max() + 10)


@pytest.mark.parametrize("kind", STORES)
def test_strategies_agree_at_arbitrary_queries(kind, rng):
    ds = STORES[kind](rng)
    uv = rng.uniform(-2, 3, (3000, 2))
    L, V = hemisphere(rng, 3000), hemisphere(rng, 3000)
    a = decode_at(ds, uv, L, V, dtype=np.float64, strategy="grouped")
    b = decode_at(ds, uv, L, V, dtype=np.float64, strategy="gather")
    assert np.abs(a - b).max() <= tol(np.float64, 64 * 16, np.abs(a).max() + 10)
    c = decode_at(ds, uv, L, V)                                   # float32 default
    assert c.dtype == np.float32 and np.abs(c - a).max() <= tol(np.float32, 64 * 16, np.abs(a).max() + 10)


def test_interpolation_is_the_36_term_blend(rng):
    """At an arbitrary query the value is sum w_t w_a w_b btf[v_a, l_b, :, t]: checked against that sum of
    reference values, with weights from the mesh and the texel rule."""
    ds = pca_store(rng)
    sampler = sampler_for(ds)
    P = 300
    uv = rng.uniform(0, 1, (P, 2))
    L, V = hemisphere(rng, P, 80), hemisphere(rng, P, 80)
    got = decode_at(sampler, uv, L, V, dtype=np.float64)
    t, tw = texel_weights(uv, 6, 5)
    vs, vw = sampler.view_mesh.weights(V)
    ls, lw = sampler.light_mesh.weights(L)
    ref = np.zeros((P, 3))
    for i in range(4):
        for a in range(3):
            for b in range(3):
                ref += (tw[:, i] * vw[:, a] * lw[:, b])[:, None] * reference_values(ds, vs[:, a], ls[:, b],
                                                                                     t[:, i] // 5, t[:, i] % 5)
    assert np.abs(got - ref).max() <= tol(np.float64, 64 * 36, np.abs(ref).max() + 10)


def test_raw_sampler_matches_the_exact_full_rank_factorization(rng):
    M, raw = _raw(rng, 4, 3)
    M32 = raw["btf"].values.reshape(M.shape).astype(np.float64)
    mean = M32.mean(axis=1)
    u, s, vt = np.linalg.svd(M32 - mean[:, None], full_matrices=False)
    full = build_compressed(raw, u, s, vt.T.reshape(4, 3, -1), mean, np.float64, {})
    uv, L, V = rng.uniform(0, 1, (500, 2)), hemisphere(rng, 500), hemisphere(rng, 500)
    a = decode_at(raw, uv, L, V, dtype=np.float64)
    b = decode_at(full, uv, L, V, dtype=np.float64)
    # both are the same convex combination of entries of M32 (to the SVD's rounding)
    assert np.abs(a - b).max() <= tol(np.float64, 64 * math.sqrt(M.size), np.abs(M32).max())


def test_reads_only_the_chunks_the_texels_need(rng):
    """V is a dask array over an object that records every region read: a query inside one corner of a
    64 x 64 texture reads the chunks its 4 texels lie in, nothing else, and no BTF-sized array."""
    ds = pca_store(rng, ny=64, nx=64, k=3, dirs=SMALL)

    class Recorder:
        def __init__(self, array):
            self.array, self.reads = array, []
            self.shape, self.dtype, self.ndim = array.shape, array.dtype, array.ndim

        def __getitem__(self, key):
            self.reads.append(key)
            return self.array[key]

    rec = Recorder(ds["V"].values)
    lazy = ds.assign(V=(("y", "x", "component"), da.from_array(rec, chunks=(16, 16, 3), asarray=True)))
    sampler = sampler_for(lazy)
    rec.reads.clear()
    uv = np.array([[(3 + 0.25) / 64, (5 + 0.5) / 64], [(20.5) / 64, (2.5) / 64]])   # chunks (0, 0) and (0, 1)
    got = decode_at(sampler, uv, [0, 0, 1.0], [0, 0, 1.0], dtype=np.float64)
    regions = sorted((k[0].start, k[1].start) for k in rec.reads)
    assert regions == [(0, 0), (0, 16)]
    ref = decode_at(ds, uv, [0, 0, 1.0], [0, 0, 1.0], dtype=np.float64)
    assert np.array_equal(got, ref)
    decode_at(sampler, uv, [0, 0, 1.0], [0, 0, 1.0])             # a second call reads nothing again
    assert len(rec.reads) == 2


def test_rank_prefix_in_decode(rng):
    ds = pca_store(rng, k=5)
    uv, L, V = rng.uniform(0, 1, (200, 2)), hemisphere(rng, 200), hemisphere(rng, 200)
    a = decode_at(ds, uv, L, V, rank=2, dtype=np.float64)
    b = decode_at(derive.prefix(ds, 2), uv, L, V, dtype=np.float64)
    assert np.abs(a - b).max() <= tol(np.float64, 64 * 8, np.abs(a).max() + 10)
    with pytest.raises(ValueError, match="rank must be in"):
        decode_at(ds, uv, L, V, rank=6)


# --------------------------------------------------------------------------------------------------------
# bad queries


@pytest.mark.parametrize("uv, light, view, pattern", [
    ([0.5, np.nan], [0, 0, 1.0], [0, 0, 1.0], r"uv\[0\] = \[0.5, nan\] is not finite"),
    ([0.5, 0.5], [0, 0, 2.0], [0, 0, 1.0], r"^light_dirs = \[0, 0, 2\] has length 2, not 1"),
    ([0.5, 0.5], [0, 0, 1.0], [[0, 0, 1.0], [0.6, 0.0, -0.8]], r"view_dirs\[1\] = \[0.6, 0, -0.8\] is below the horizon"),
    ([0.5, 0.5], [np.inf, 0, 1.0], [0, 0, 1.0], r"light_dirs = \[inf, 0, 1\] is not finite"),
    ([0.5, 0.5, 0.1], [0, 0, 1.0], [0, 0, 1.0], r"uv must have shape \(..., 2\)"),
    ([0.5, 0.5], [0, 1.0], [0, 0, 1.0], r"light_dirs must have shape \(..., 3\)"),
    ([[0.5, 0.5]] * 3, [[0, 0, 1.0]] * 2, [0, 0, 1.0], r"do not broadcast"),
])
def test_bad_queries_raise_one_clear_error(uv, light, view, pattern, rng):
    ds = pca_store(rng, dirs=SMALL)
    with pytest.raises(QueryError, match=pattern) as info:
        decode_at(ds, np.asarray(uv), np.asarray(light), np.asarray(view))
    assert "\n" not in str(info.value)


def test_horizon_clamp_and_normalization_are_documented_behaviours(rng):
    ds = pca_store(rng, dirs=SMALL)
    below = np.array([0.8, 0.0, -0.6])
    on = np.array([1.0, 0.0, 0.0])
    a = decode_at(ds, [0.3, 0.3], below, [0, 0, 1.0], horizon="clamp", dtype=np.float64)
    b = decode_at(ds, [0.3, 0.3], on, [0, 0, 1.0], dtype=np.float64)
    assert np.array_equal(a, b)
    # lengths within 1e-3 of 1 are normalized, not refused
    c = decode_at(ds, [0.3, 0.3], on * (1 + 5e-4), [0, 0, 1.0], dtype=np.float64)
    assert np.abs(c - b).max() <= tol(np.float64, 64, np.abs(b).max())
    with pytest.raises(QueryError, match="straight down"):
        decode_at(ds, [0.3, 0.3], [0, 0, -1.0], [0, 0, 1.0], horizon="clamp")


def test_out_of_range_texel_operations_raise(rng):
    ds = pca_store(rng)
    with pytest.raises(IndexError, match=r"texel rows 4:9 is not a non-empty range inside \[0, 6\)"):
        derive.crop(ds, slice(4, 9), None)
    with pytest.raises(ValueError, match="positive"):
        derive.tile(ds, (0, 3))
    with pytest.raises(ValueError, match="does not divide"):
        derive.mip(ds, 1)                                           # 6 x 5 texels
    with pytest.raises(ValueError, match=r"k must be in \[1, 5\]"):
        derive.prefix(ds, 6)


# --------------------------------------------------------------------------------------------------------
# compressed-domain operations commute with decoding


def _centres(ny, nx):
    yy, xx = np.meshgrid(np.arange(ny), np.arange(nx), indexing="ij")
    return yy.ravel(), xx.ravel(), np.stack([(xx.ravel() + 0.5) / nx, (yy.ravel() + 0.5) / ny], axis=1)


def _dirs(rng, n):
    return hemisphere(rng, n, 85), hemisphere(rng, n, 85)


@pytest.mark.parametrize("kind", STORES)
def test_crop_commutes_with_decoding(kind, rng):
    ds = STORES[kind](rng, ny=6, nx=5)
    out = derive.crop(ds, slice(1, 4), slice(2, 5))
    assert out.attrs["derived"][-1] == {"op": "crop", "y": [1, 4], "x": [2, 5]}
    yy, xx, uv = _centres(3, 3)
    L, V = _dirs(rng, yy.size)
    got = decode_at(out, uv, L, V, dtype=np.float64)
    ref = decode_at(ds, np.stack([(xx + 2 + 0.5) / 5, (yy + 1 + 0.5) / 6], 1), L, V, dtype=np.float64)
    assert np.abs(got - ref).max() <= tol(np.float64, 4096, np.abs(ref).max() + 10)


@pytest.mark.parametrize("kind", STORES)
def test_tile_commutes_with_decoding_everywhere(kind, rng):
    """A window of two by three whole periods is the same periodic texture: equal at any uv."""
    ds = STORES[kind](rng, ny=6, nx=5)
    out = derive.tile(ds, (12, 15), origin=(3, -2))
    uv = rng.uniform(0, 1, (500, 2))
    L, V = _dirs(rng, 500)
    got = decode_at(out, uv, L, V, dtype=np.float64)
    src = np.stack([(uv[:, 0] * 15 - 2) / 5, (uv[:, 1] * 12 + 3) / 6], axis=1)
    ref = decode_at(ds, src, L, V, dtype=np.float64)
    assert np.abs(got - ref).max() <= tol(np.float64, 4096, np.abs(ref).max() + 10)


@pytest.mark.parametrize("kind", ["pca", "per-channel"])
def test_mip_is_the_box_filter_of_the_decoded_texels(kind, rng):
    ds = STORES[kind](rng, ny=8, nx=4)
    out = derive.mip(ds, 1)
    yy, xx, uv = _centres(4, 2)
    L, V = _dirs(rng, yy.size)
    got = decode_at(out, uv, L, V, dtype=np.float64)
    ref = np.zeros_like(got)
    for dy in (0, 1):
        for dx in (0, 1):
            ref += decode_at(ds, np.stack([(2 * xx + dx + 0.5) / 4, (2 * yy + dy + 0.5) / 8], 1), L, V,
                             dtype=np.float64) / 4
    assert np.abs(got - ref).max() <= tol(np.float64, 4096, np.abs(ref).max() + 10)
    chain = derive.mip_levels(ds)
    assert [level.sizes["y"] for level in chain] == [8, 4, 2]          # 2**3 does not divide nx = 4


def test_localpca_mip_within_clusters_and_refused_across(rng):
    labels = np.repeat(np.repeat(np.array([[0, 1], [2, 0]]), 2, axis=0), 2, axis=1)   # 2 x 2 boxes of one cluster
    ds = localpca_store(rng, ny=4, nx=4, labels=labels)
    out = derive.mip(ds, 1)
    yy, xx, uv = _centres(2, 2)
    L, V = _dirs(rng, 4)
    ref = sum(decode_at(ds, np.stack([(2 * xx + dx + 0.5) / 4, (2 * yy + dy + 0.5) / 4], 1), L, V,
                        dtype=np.float64) for dy in (0, 1) for dx in (0, 1)) / 4
    assert np.abs(decode_at(out, uv, L, V, dtype=np.float64) - ref).max() <= tol(np.float64, 4096, 10)
    mixed = localpca_store(rng, ny=4, nx=4, labels=np.arange(16).reshape(4, 4) % 3)
    with pytest.raises(BTFFormatError, match="4 of 4 boxes of this mip mix LocalPCA clusters"):
        derive.mip(mixed, 1)


def test_localpca_crop_drops_unused_clusters(rng):
    labels = np.array([[0, 0, 1, 1], [0, 0, 1, 1], [2, 2, 2, 2]])
    ds = localpca_store(rng, ny=3, nx=4, labels=labels)
    out = derive.crop(ds, slice(0, 2), slice(2, 4))
    assert out.sizes["cluster_id"] == 1 and out["cluster_size"].values.tolist() == [4]


@pytest.mark.parametrize("kind", STORES)
def test_prefix_commutes_with_decoding(kind, rng):
    ds = STORES[kind](rng)
    out = derive.prefix(ds, 2)
    uv = rng.uniform(0, 1, (300, 2))
    L, V = _dirs(rng, 300)
    got = decode_at(out, uv, L, V, dtype=np.float64)
    if kind == "per-channel":   # min(2, k_c) per channel: (2, 2, 1) of (4, 2, 1)
        assert out.attrs["channel_ranks"] == {"Y": 2, "Co": 2, "Cg": 1}
        ref = decode_at(per_channel_prefix_reference(ds, {"Y": 2, "Co": 2, "Cg": 1}), uv, L, V, dtype=np.float64)
    else:
        ref = decode_at(ds, uv, L, V, rank=2, dtype=np.float64)
    assert np.abs(got - ref).max() <= tol(np.float64, 4096, np.abs(ref).max() + 10)


def per_channel_prefix_reference(ds, keep):
    return ds.isel({f"component_{name}": slice(0, k) for name, k in keep.items()})


@pytest.mark.parametrize("op", ["crop", "tile", "mip"])
def test_derived_factors_are_orthonormal_and_fewer_where_the_texels_are(op, rng):
    ds = pca_store(rng, ny=8, nx=4, k=5)
    out = {"crop": lambda: derive.crop(ds, slice(0, 2), slice(0, 1)), "tile": lambda: derive.tile(ds, (16, 4)),
           "mip": lambda: derive.mip(ds, 2)}[op]()
    k = out.sizes["component"]
    if op == "crop":
        assert k == 2                                             # two texels: at most two components
    if op == "mip":   # 2 x 1 texels, and V is centred (the SVD of the centred matrix): the two box means of V
        assert k == 1  # sum to zero, so they span one direction
    U = out["U"].values.reshape(-1, k)
    V = out["V"].values.reshape(-1, k)
    assert np.abs(U.T @ U - np.eye(k)).max() <= tol(np.float64, 64 * math.sqrt(U.shape[0]))
    assert np.abs(V.T @ V - np.eye(k)).max() <= tol(np.float64, 64 * math.sqrt(V.shape[0]))
    assert np.all(np.diff(out["S"].values) <= 0)


def test_derived_stores_round_trip_through_write_compressed(rng, tmp_path):
    from btfdist.io.compressed import open_compressed, write_compressed

    ds = pca_store(rng, ny=8, nx=4, k=3, dtype=np.float32)
    for name, out in (("crop", derive.crop(ds, slice(2, 6), None)), ("tile", derive.tile(ds, (5, 9), (7, 1))),
                      ("mip", derive.mip(ds, 1)), ("prefix", derive.prefix(ds, 2))):
        path = write_compressed(out, tmp_path / f"{name}.zarr")
        back = open_compressed(path)
        assert back.attrs["derived"][-1]["op"] == name
        uv = rng.uniform(0, 1, (50, 2))
        a = decode_at(back, uv, [0, 0, 1.0], [0.6, 0, 0.8])
        b = decode_at(out, uv, [0, 0, 1.0], [0.6, 0, 0.8])
        assert np.array_equal(a, b)


# --------------------------------------------------------------------------------------------------------
# a Lambertian material on a sphere against the analytic shading


def test_lambertian_sphere_renders_to_the_analytic_shading():
    """The synthetic Lambertian material (uniform albedo a, cosine in the data: L = a / pi * cos theta_l)
    rendered on a sphere: per pixel the value is a / pi times the barycentric blend of cos theta at the
    3 sampled lights around the local light (the blend over views is exact: L does not depend on the view).
    Linear interpolation of f = cos theta in parabolic coordinates q errs by at most (M / 2) sum_i w_i |x_i -
    q|^2 with M = 4 the largest Hessian norm of f = (1 - |q|^2) / (1 + |q|^2) on the unit disc; beyond the
    last sampled ring (ring vertices) the value is a convex combination of the samples' values."""
    from btfdist.synth.materials import surface_maps, synthesize
    from btfdist.viz.render import geometry, render

    raw = synthesize("lambert", 8, "ubo2003", 0).compute()
    M = raw["btf"].values.reshape(-1, 64).astype(np.float64)
    mean = M.mean(axis=1)
    u, s, vt = np.linalg.svd(M - mean[:, None], full_matrices=False)
    ds = build_compressed(raw, u[:, :1], s[:1], vt[:1].T.reshape(8, 8, 1), mean, np.float32,
                          {"raw_attrs": dict(raw.attrs)})
    albedo = surface_maps("lambert", 8, 0)["albedo"][:, 0, 0]     # uniform
    cos_l = np.cos(np.radians(raw["light_theta"].values))
    analytic_data = albedo[None, None, :, None, None] / np.pi * cos_l[None, :, None, None, None]
    assert np.abs(raw["btf"].values - analytic_data).max() <= tol(np.float32, 4, albedo.max())   # the model holds
    light, view = (50.0, 20.0), (30.0, -70.0)
    image = render(ds, shape="sphere", size=96, light=light, view=view, dtype=np.float64)
    geo = geometry("sphere", 96, view)
    lw = to_vectors(*light)
    frame = np.stack([geo.tangent, geo.bitangent, geo.normal], axis=1)
    local = frame @ lw
    lit = local[:, 2] > 0
    hdr = image.hdr.reshape(-1, 3)[np.flatnonzero(geo.mask.ravel())]
    assert np.all(hdr[~lit] == 0)
    sampler = sampler_for(ds)
    local = local[lit] / np.linalg.norm(local[lit], axis=1, keepdims=True)
    tri, w = sampler.light_mesh.locate(local)
    verts = sampler.light_mesh.triangles[tri]
    q = local[:, :2] / (1 + local[:, 2:3])
    analytic = albedo[None, :] / np.pi * local[:, 2:3]
    got = hdr[lit]
    real = np.all(verts < sampler.light_mesh.n_samples, axis=1)
    x = sampler.light_mesh.points[verts[real]]
    bound = 2.0 * np.einsum("pi,pi->p", w[real], ((x - q[real, None, :]) ** 2).sum(axis=2))
    store_error = 1e-6   # float32 factors of values ~0.16 (eps32 * 10) and the rank-1 residual of the SVD
    err = np.abs(got[real] - analytic[real])
    assert np.all(err <= albedo / np.pi * bound[:, None] + store_error)
    assert err.max() > 0   # (the interpolation does err: the test would see a wrong triangle)
    cos_samples = np.cos(np.radians(UBO2003.theta))[sampler.light_mesh.source[verts[~real]]]
    lo, hi = cos_samples.min(axis=1), cos_samples.max(axis=1)
    value = got[~real] / (albedo / np.pi)
    assert np.all((value >= lo[:, None] - 1e-5) & (value <= hi[:, None] + 1e-5))
    assert real.sum() > 1000 and (~real).sum() > 10      # both regions are exercised


# --------------------------------------------------------------------------------------------------------
# the GPU twin


@pytest.mark.gpu
def test_cupy_decode_equals_numpy(rng):
    import cupy

    ds = pca_store(rng, ny=16, nx=16, k=5)
    uv = rng.uniform(0, 1, (5000, 2))
    L, V = hemisphere(rng, 5000), hemisphere(rng, 5000)
    a = decode_at(ds, uv, L, V, dtype=np.float64)
    b = decode_at(ds, cupy.asarray(uv), cupy.asarray(L), cupy.asarray(V), dtype=np.float64)
    assert isinstance(b, cupy.ndarray)
    assert np.abs(cupy.asnumpy(b) - a).max() <= tol(np.float64, 4096, np.abs(a).max() + 10)
    lp = localpca_store(rng)
    a = decode_at(lp, uv, L, V, dtype=np.float64)
    b = decode_at(lp, cupy.asarray(uv), cupy.asarray(L), cupy.asarray(V), dtype=np.float64)
    assert np.abs(cupy.asnumpy(b) - a).max() <= tol(np.float64, 4096, np.abs(a).max() + 10)
