"""The kernels issue 20 made faster, against exact references: CholeskyQR2 bases (and the Householder fallback
where the input is ill conditioned), sums of squares, column norms, max |x| without temporaries, and the
one-sweep centring of a float32 block (its checks, mean, energy and peak)."""

from __future__ import annotations

import numpy as np
import pytest

from btfdist.linalg import empca
from btfdist.linalg.empca import centre_rows, column_sums_of_squares, orthonormal_basis, peak_magnitude, sum_of_squares

EPS = np.finfo(np.float64).eps


def _with_condition(rng, m, c, cond):
    """m x c with singular values logspaced from 1 to 1/cond, random singular vectors (exactly known)."""
    u, _ = np.linalg.qr(rng.standard_normal((m, c)))
    v, _ = np.linalg.qr(rng.standard_normal((c, c)))
    return (u * np.logspace(0, -np.log10(cond), c)) @ v.T


@pytest.mark.parametrize("cond", [1.0, 1e2, 1e3, 9e3,   # CholeskyQR2 territory
                                  2e4, 1e6, 1e10, 1e15])  # Householder fallback (estimate above the limit)
@pytest.mark.parametrize("m, c", [(19683, 52), (300, 24), (52, 52)])
def test_orthonormal_basis_is_orthonormal_and_spans_the_input(m, c, cond):
    rng = np.random.default_rng(int(cond) % 97 + m)
    a = _with_condition(rng, m, c, cond)
    q = orthonormal_basis(a)
    assert q.shape == (m, c) and q.dtype == np.float64
    # Householder and CholeskyQR2 both reach O(eps) orthogonality, a few eps per column
    assert np.abs(q.T @ q - np.eye(c)).max() <= 20 * c * EPS
    # the span: the residual of a's projection is at rounding level relative to ||a||_2 = 1 (times cond's
    # share for the fallback: columns below eps * cond are rounding noise in a either way)
    assert np.linalg.norm(a - q @ (q.T @ a), 2) <= 50 * np.sqrt(m * c) * EPS


def test_orthonormal_basis_of_rank_deficient_and_zero_inputs_is_never_nan():
    rng = np.random.default_rng(3)
    low = rng.standard_normal((500, 5)) @ rng.standard_normal((5, 20))   # rank 5 of 20 columns
    for a in (low, np.zeros((500, 20)), np.ones((500, 20))):
        q = orthonormal_basis(a)
        assert np.isfinite(q).all()
        assert np.abs(q.T @ q - np.eye(20)).max() <= 1e-12
        assert np.linalg.norm(a - q @ (q.T @ a)) <= 1e-12 * max(1.0, np.linalg.norm(a))


def test_orthonormal_basis_takes_float32_input_and_returns_float64():
    a = np.random.default_rng(4).standard_normal((1000, 30)).astype(np.float32)
    q = orthonormal_basis(a)
    assert q.dtype == np.float64 and np.abs(q.T @ q - np.eye(30)).max() <= 1e-13


@pytest.mark.parametrize("shape", [(19683, 333), (7, 5000), (1, 1), (40, 0)])
def test_sums_of_squares_and_peak_against_float64(shape):
    rng = np.random.default_rng(5)
    a = (rng.standard_normal(shape) * 10 + 3).astype(np.float32)
    ref = a.astype(np.float64)
    exact_cols = np.sum(ref * ref, axis=0)
    # float64 accumulation of exactly representable products (a float32 squared is exact in float64):
    # relative error at most the number of terms times eps64
    cols = column_sums_of_squares(a)
    assert cols.dtype == np.float64 and cols.shape == (shape[1],)
    np.testing.assert_allclose(cols, exact_cols, rtol=max(shape[0], 1) * EPS, atol=0)
    total = float(sum_of_squares(a))
    assert abs(total - exact_cols.sum()) <= max(a.size, 1) * EPS * exact_cols.sum()
    assert peak_magnitude(a) == (float(np.abs(ref).max()) if a.size else 0.0)
    assert peak_magnitude(-np.abs(a)) == (float(np.abs(ref).max()) if a.size else 0.0)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_squares_of_slabs_far_apart_in_magnitude_take_one_scale(xp, dtype):
    # Slabs of 4096 columns at 1e30, 1, 1e-10 and 1e-30: the scale is the whole array's (a per-slab peak is two
    # generic-kernel reductions per strided slab on CuPy, no CUB). Squares below 2**-126 of the largest may
    # flush, nothing else may move: the total and every column to the dtype's rounding of its squares.
    rng = np.random.default_rng(6)
    magnitudes = np.repeat([1e30, 1.0, 1e-10, 1e-30], 4096)
    host = (rng.uniform(0.5, 1.0, (40, magnitudes.size)) * magnitudes).astype(dtype)
    a = xp.asarray(host)
    ref = host.astype(np.float64)
    exact_cols = np.sum(ref * ref, axis=0)
    largest = float(np.max(ref * ref))
    floor = 40 * 2.0**-126 * largest   # a column's squares that may flush
    rounding = float(np.finfo(dtype).eps)   # a square of the dtype, then float64 sums: n eps64 per n terms
    cols = empca.to_numpy(column_sums_of_squares(a))
    assert cols.dtype == np.float64
    np.testing.assert_allclose(cols, exact_cols, rtol=rounding + 40 * EPS, atol=floor)
    # Columns well above the floor are kept (on CuPy float32 the slabs at 1, 1e-10 and 1e-30 are below it:
    # their squares flush; NumPy's float32 squares are taken in float64 and keep every slab).
    assert np.all(cols[exact_cols > 2 * floor] > 0)
    total = float(sum_of_squares(a))
    assert total == pytest.approx(exact_cols.sum(), rel=rounding + host.size * EPS)
    assert float(sum_of_squares(a, peak=peak_magnitude(a))) == total


@pytest.mark.parametrize("scale", [1.0, 1e-30, 1e30])
@pytest.mark.parametrize("m", [1, 31, 32, 77])   # fewer rows than a slab, exactly one, a short last slab
@pytest.mark.parametrize("in_place", [False, True])
def test_centre_rows_is_the_float64_centring(scale, m, in_place, monkeypatch):
    """Means, energy, peak and centred values against float64: each centred value is the exact float64
    difference rounded once to float32; the sums are float64 sums of exact terms (at most the count of terms
    times eps64 off), at scales where float32 squares would underflow or overflow. Slabs of 32 rows here."""
    rng = np.random.default_rng(m)
    s = 301
    monkeypatch.setattr(empca, "SLAB_BYTES", 32 * 8 * s)
    a = ((rng.standard_normal((m, s)) + rng.uniform(-3, 3, (m, 1))) * scale).astype(np.float32)
    given = a.copy()
    exact = a.astype(np.float64)
    mean = exact.mean(axis=1)
    centred = exact - mean[:, None]
    out = a if in_place else None
    moments = centre_rows(a, out=out)
    result = a if in_place else None
    assert moments.stopped is None
    np.testing.assert_allclose(moments.mean, mean, rtol=s * EPS, atol=0)
    energy = float(np.sum(centred**2))
    assert abs(moments.energy - energy) <= 4 * s * m * EPS * energy
    assert moments.peak == float(np.abs(exact).max())
    if in_place:
        np.testing.assert_array_equal(result, centred.astype(np.float32))
    else:
        np.testing.assert_array_equal(a, given)   # not modified


def test_centre_rows_writes_into_out_and_leaves_the_block():
    a = np.arange(12, dtype=np.float32).reshape(3, 4)
    out = np.full_like(a, np.nan)
    moments = centre_rows(a, out=out)
    np.testing.assert_array_equal(out, a - a.mean(axis=1, keepdims=True))
    np.testing.assert_array_equal(a, np.arange(12, dtype=np.float32).reshape(3, 4))
    np.testing.assert_array_equal(moments.mean, [1.5, 5.5, 9.5])


@pytest.mark.parametrize("bad, stopped", [(np.nan, "non-finite"), (np.inf, "non-finite"), (-np.inf, "non-finite"),
                                          (3e38, "too large")])
def test_centre_rows_stops_before_the_first_bad_slab(bad, stopped, monkeypatch):
    """A NaN/Inf, or a value above the limit, in row 40 (the second slab of 32 rows): the first slab is
    centred, the second and later are left as given, and the peak is that of the rows left as given."""
    monkeypatch.setattr(empca, "SLAB_BYTES", 32 * 8 * 50)
    rng = np.random.default_rng(1)
    a = rng.uniform(1, 2, (70, 50)).astype(np.float32)
    a[40, 7] = bad
    given = a.copy()
    moments = centre_rows(a, out=a, limit=1e30)
    assert moments.stopped == stopped
    np.testing.assert_array_equal(a[32:], given[32:])
    np.testing.assert_allclose(a[:32].mean(axis=1), 0, atol=1e-6)
    if stopped == "too large":
        assert moments.peak == float(np.float32(3e38)) and np.isfinite(a).all()
    else:
        assert int((~np.isfinite(a)).sum()) == 1   # the first slab's centring made no Inf of its own


def test_centre_rows_takes_only_c_ordered_float32():
    for bad in (np.zeros((3, 4)), np.zeros((3, 4), np.float32, order="F")[:, :3], np.zeros(4, np.float32)):
        with pytest.raises(TypeError, match="C-ordered 2-D float32"):
            centre_rows(bad)
