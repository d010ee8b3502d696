"""Synthetic BTFs: exact answers of the shading model, rank bounds, reciprocity, laziness, determinism."""

import dask
import numpy as np
import pytest

from btfdist.model.layout import as_matrix
from btfdist.io.stores import open_btf
from btfdist.model.directions import ring_set
from btfdist.synth import materials as synth
from btfdist.synth.materials import MATERIALS, Material, Mosaic, surface_maps, synthesize, write_synthetic

FLAT = dict(shadows=False, masking=False, parallax=False)
SIZE = 16
# float32 data: singular values of a rank-r matrix beyond r sit at ~1e-7 of the largest; real ones far above.
RANK_TOL = 1e-5


def _values(ds):
    with dask.config.set(scheduler="sync"):
        return ds["btf"].values.astype(np.float64)


def _rank(matrix) -> int:
    s = np.linalg.svd(np.asarray(matrix, dtype=np.float64), compute_uv=False)
    rank = int(np.sum(s > RANK_TOL * s[0]))
    assert rank == len(s) or s[rank - 1] > 100 * RANK_TOL * s[0], "no clear gap: the rank is ambiguous"
    return rank


def _cos(dirset):
    return np.cos(np.deg2rad(dirset.theta))


# --------------------------------------------------------------------------------------------------------
# known answers of the shading model


def test_flat_lambert_one_colour_is_exact_and_rank_one(small_set):
    ds = synthesize("lambert", SIZE, small_set, **FLAT)
    values = _values(ds)
    albedo = surface_maps("lambert", SIZE)["albedo"][:, 0, 0]
    expected = albedo[None, None, :] / np.pi * _cos(small_set)[None, :, None]  # (view, light, channel)
    np.testing.assert_allclose(values, np.broadcast_to(expected[..., None, None], values.shape), rtol=2e-7)
    M = as_matrix(ds).compute()
    assert _rank(M) == 1  # one colour everywhere: every column is the same vector
    for c in range(3):
        assert _rank(M[c::3]) == 1


def test_flat_lambert_two_colours_rank(small_set):
    # albedo = dark + (bright - dark) * p(x): an affine function of one pattern, so the colours span two
    # dimensions; times one Lambert lobe, the matrix has rank exactly 2 (<= 3 for any albedo), 1 per channel.
    material = Material("two-tone", "gravel", relief=0.0, dark=(0.05, 0.10, 0.02), bright=(0.6, 0.3, 0.5),
                        specular=0.0)
    M = as_matrix(synthesize(material, SIZE, small_set, **FLAT)).compute()
    assert _rank(M) == 2
    for c in range(3):
        assert _rank(M[c::3]) == 1


def test_mosaic_rank_matches_the_model(small_set):
    # K flat materials of one colour each (no relief, so shadowing, masking and parallax do nothing): every
    # column is one of K BRDF vectors, rank K.
    mosaic = MATERIALS["mosaic"]
    K = len(mosaic.parts)
    M = as_matrix(synthesize(mosaic, SIZE, small_set, **FLAT)).compute()
    assert _rank(M) == K
    # Textured albedo in each part: the diffuse parts span the colours in use (all 3 dimensions here) times
    # the one Lambert lobe, plus one gray specular lobe per part: rank 3 + K.
    colours = [((0.05, 0.01, 0.01), (0.6, 0.1, 0.1)), ((0.01, 0.05, 0.01), (0.1, 0.6, 0.1)),
               ((0.01, 0.01, 0.05), (0.1, 0.1, 0.6))]
    parts = tuple(Material(f"part{k}", "gravel", relief=0.0, dark=d, bright=b, roughness=r, f0=f)
                  for k, ((d, b), (r, f)) in enumerate(zip(colours, [(0.2, 0.04), (0.5, 0.1), (0.3, 0.6)])))
    M = as_matrix(synthesize(Mosaic("textured", parts, cells=2), SIZE, small_set, **FLAT)).compute()
    assert _rank(M) == 3 + len(parts)


def test_relief_lambert_is_albedo_times_cosine(small_set):
    material = Material("bumpy", "gravel", relief=8.0, dark=(0.1, 0.1, 0.1), bright=(0.5, 0.4, 0.3), specular=0.0)
    values = _values(synthesize(material, SIZE, small_set, **FLAT))
    maps = surface_maps(material, SIZE)
    n = maps["normal"]
    assert n[2].min() < 0.95  # the normals really vary
    n_l = np.einsum("ld,dyx->lyx", small_set.vectors(), n)
    n_v = np.einsum("vd,dyx->vyx", small_set.vectors(), n)
    expected = (maps["albedo"][None, None] / np.pi * np.maximum(n_l, 0)[None, :, None]
                * (n_v > 0)[:, None, None])
    np.testing.assert_allclose(values, expected, rtol=1e-6, atol=1e-9)


def test_flat_ggx_matches_textbook_formula(small_set):
    material = Material("glossy", None, bright=(0.3, 0.2, 0.1), roughness=0.25, f0=0.08, specular=0.7)
    values = _values(synthesize(material, 4, small_set, **FLAT))[..., 0, 0]  # (view, light, channel)
    albedo = surface_maps(material, 4)["albedo"][:, 0, 0]
    v = small_set.vectors()[:, None, :]
    l = small_set.vectors()[None, :, :]
    h = (v + l) / np.linalg.norm(v + l, axis=-1, keepdims=True)
    nl, nv, nh, vh = l[..., 2], v[..., 2], h[..., 2], np.sum(v * h, axis=-1)
    a2 = 0.25 ** 2
    D = a2 / (np.pi * (nh ** 2 * (a2 - 1) + 1) ** 2)
    F = 0.08 + 0.92 * (1 - vh) ** 5

    def G1(x):
        return 2 * x / (x + np.sqrt(a2 + (1 - a2) * x ** 2))

    brdf = albedo / np.pi + (0.7 * D * F * G1(nl) * G1(nv) / (4 * nl * nv))[..., None]
    np.testing.assert_allclose(values, brdf * nl[..., None], rtol=1e-6)
    # the highlight sits in the mirror direction: light (40, 0) -> view (40, 180)
    light = int(np.flatnonzero((small_set.theta == 40) & (small_set.phi == 0))[0])
    mirror = int(np.flatnonzero((small_set.theta == 40) & (small_set.phi == 180))[0])
    assert values[:, light, 0].argmax() == mirror


# --------------------------------------------------------------------------------------------------------
# reciprocity


def _reciprocity_gap(values, dirset, normal):
    """max |L(v, l) (n.v) - L(l, v) (n.l)| relative to the largest value: zero iff L / (n.l) is reciprocal."""
    n_d = np.maximum(np.einsum("kd,dyx->kyx", dirset.vectors(), normal), 0)  # (direction, y, x)
    a = values * n_d[:, None, None]  # L(v, l) (n.v)
    b = np.swapaxes(values, 0, 1) * n_d[None, :, None]  # L(l, v) (n.l), indexed [v, l]
    return np.abs(a - b).max() / np.abs(a).max()


@pytest.mark.parametrize("flags, reciprocal", [
    (FLAT, True),                                                        # no mesoscale effects
    (dict(shadows=True, masking=True, parallax=False), True),            # same visibility toward l and v
    (dict(shadows=True, masking=False, parallax=False), False),          # shadows alone break the symmetry
    (dict(shadows=False, masking=False, parallax=True), False),          # parallax moves only the view lookup
])
def test_reciprocity(small_set, flags, reciprocal):
    values = _values(synthesize("brick", SIZE, small_set, **flags))  # views == lights
    gap = _reciprocity_gap(values, small_set, surface_maps("brick", SIZE)["normal"])
    if reciprocal:
        assert gap < 1e-6
    else:
        assert gap > 1e-2


# --------------------------------------------------------------------------------------------------------
# mesoscale effects


def test_visibility_march_against_a_wall():
    height = np.zeros((5, 30))
    height[:, 15] = 3.0  # a wall three texels high at x = 15
    py, px = np.full(4, 2.0), np.array([11.0, 13.0, 17.0, 20.0])
    h0 = np.zeros(4)
    from_plus_x = np.array([np.sin(np.pi / 4), 0, np.cos(np.pi / 4)])  # 45 degrees: rises 1 per texel
    from_minus_x = from_plus_x * [-1, 1, 1]
    # Toward +x the ray from x = 13 passes x = 15 at height 2 < 3 (blocked); from x = 11 at height 4 (clear).
    np.testing.assert_array_equal(synth._visibility(height, py, px, h0, from_plus_x, 3.0), [1, 0, 1, 1])
    np.testing.assert_array_equal(synth._visibility(height, py, px, h0, from_minus_x, 3.0), [1, 1, 0, 1])
    np.testing.assert_array_equal(synth._visibility(height, py, px, h0, np.array([0, 0, 1.0]), 3.0), 1)


@pytest.mark.parametrize("effect", ["shadows", "masking"])
def test_shadows_and_masking_only_remove_light(small_set, effect):
    off = _values(synthesize("brick", SIZE, small_set, **FLAT))
    on = _values(synthesize("brick", SIZE, small_set, **{**FLAT, effect: True}))
    assert np.all(on <= off)
    assert (on < off * 0.5).mean() > 0.01  # and visibly so
    frontal = 0
    axis = 1 if effect == "shadows" else 0  # the frontal light casts no shadow; the frontal view sees all
    np.testing.assert_array_equal(np.take(on, frontal, axis), np.take(off, frontal, axis))


def test_parallax_moves_oblique_views_only(small_set):
    off = _values(synthesize("gravel", SIZE, small_set, **FLAT))
    on = _values(synthesize("gravel", SIZE, small_set, **{**FLAT, "parallax": True}))
    np.testing.assert_array_equal(on[0], off[0])  # view 0 is frontal: no offset
    assert np.abs(on[1:] - off[1:]).max() > 0.1 * off.max()


def test_surface_normals_follow_the_height_gradient():
    maps = surface_maps("brick", 32)
    h, n = maps["height"], maps["normal"]
    np.testing.assert_allclose(n[0, :, 1:-1] / n[2, :, 1:-1], -(h[:, 2:] - h[:, :-2]) / 2, atol=1e-12)
    np.testing.assert_allclose(n[1, 1:-1] / n[2, 1:-1], -(h[2:] - h[:-2]) / 2, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(n, axis=0), 1, atol=1e-12)
    assert 0 <= h.min() < h.max() <= MATERIALS["brick"].relief / synth.MAX_PIXELS_PER_TEXEL


# --------------------------------------------------------------------------------------------------------
# laziness, chunking, determinism


def test_lazy_one_task_per_chunk(small_set, monkeypatch):
    calls = []
    render = synth._render_tile
    monkeypatch.setattr(synth, "_render_tile", lambda *a: calls.append(a[1:]) or render(*a))
    ds = synthesize("grass", SIZE, small_set, chunk_texels=3 * SIZE)
    assert calls == []  # building the dataset renders nothing
    assert ds["btf"].data.chunks[3:] == ((3, 3, 3, 3, 3, 1), (SIZE,))
    _values(ds)
    assert sorted(calls) == [(y, min(y + 3, SIZE), 0, SIZE) for y in range(0, SIZE, 3)]


@pytest.mark.parametrize("chunk_texels", [5, 2 * SIZE + 3, (4, 4)])
def test_values_do_not_depend_on_chunks(small_set, chunk_texels):
    whole = _values(synthesize("brick", SIZE, small_set))  # one chunk
    np.testing.assert_array_equal(_values(synthesize("brick", SIZE, small_set, chunk_texels=chunk_texels)), whole)


@pytest.mark.parametrize("material", sorted(MATERIALS))
def test_finite_nonnegative_deterministic(small_set, material):
    a = _values(synthesize(material, SIZE, small_set, seed=3, noise=0.05))
    assert np.isfinite(a).all() and a.min() >= 0 and a.max() > 0
    np.testing.assert_array_equal(a, _values(synthesize(material, SIZE, small_set, seed=3, noise=0.05)))
    assert not np.array_equal(a, _values(synthesize(material, SIZE, small_set, seed=4, noise=0.05)))


def test_noise_statistics(small_set):
    clean = _values(synthesize("lambert", 32, small_set, **FLAT))
    noisy = _values(synthesize("lambert", 32, small_set, noise=0.05, **FLAT))
    ratio = noisy / clean
    # multiplicative N(1, 0.05^2) over ~500,000 values: mean and std within a few standard errors
    assert abs(ratio.mean() - 1) < 5 * 0.05 / np.sqrt(ratio.size)
    assert abs(ratio.std() - 0.05) < 5e-4


def test_shipped_ubo_shapes():
    ds = synthesize("brick", 4, "ubo2014")
    assert ds["btf"].shape == (151, 151, 3, 4, 4)
    assert ds.attrs["sampling"] == "ubo2014-151" and ds.attrs["cosine_in_data"] is True
    assert synthesize("brick", (3, 5), "ubo2003")["btf"].shape == (81, 81, 3, 3, 5)


def test_write_synthetic_round_trip(small_set, tmp_path):
    path = write_synthetic(tmp_path / "syn.zarr", "gravel", SIZE, small_set, seed=2, tile=(5, SIZE))
    opened = open_btf(path)
    assert opened["btf"].data.chunks[3] == (5, 5, 5, 1)
    np.testing.assert_array_equal(opened["btf"].values, _values(synthesize("gravel", SIZE, small_set, seed=2)))
    assert opened.attrs["sampling"] == "test-13"
    assert opened.attrs["synth_material"] == "gravel" and opened.attrs["synth_seed"] == 2
    assert "material=gravel" in opened.attrs["source"]


@pytest.mark.parametrize("kwargs, message", [
    (dict(material="marble"), "unknown material 'marble'; choose one of brick, grass"),
    (dict(size=0), "size must be a positive integer"),
    (dict(size=(4, 0)), "size must be a positive integer"),
    (dict(noise=-0.1), "noise must be a finite number >= 0"),
    (dict(noise=float("nan")), "noise must be a finite number >= 0"),
    (dict(seed=-1), "seed must be a non-negative integer"),
    (dict(sampling="ubo1999"), "unknown direction set"),
    (dict(sampling=ring_set([0, 88], [1, 4])), "theta = 88 degrees; a material with relief supports up to 85"),
    (dict(chunk_texels=0), "chunk_texels must be positive"),
])
def test_bad_arguments(kwargs, message):
    args = dict(material="brick", size=8, sampling="ubo2003")
    args.update(kwargs)
    with pytest.raises(ValueError, match=message):
        synthesize(**args)


def test_grazing_sets_are_fine_without_relief():
    assert synthesize("lambert", 4, ring_set([0, 90], [1, 4]))["btf"].shape == (5, 5, 3, 4, 4)


def test_material_validation():
    with pytest.raises(ValueError, match="roughness must be in"):
        Material("bad", roughness=0.0)
    with pytest.raises(ValueError, match="3 non-negative values"):
        Material("bad", bright=(1, 2))
