"""Error measures against hand-computed values and closed forms."""

import math

import numpy as np
import pytest

from _reference import random_orthonormal, tol
from btfdist.linalg import (abrdf_rmse, captured_energy, error_terms, largest_principal_angle, reconstruct,
                            relative_frobenius_error)


def test_abrdf_rmse_is_the_mean_of_per_column_rmse(xp):
    M = np.zeros((4, 2))
    approx = np.array([[1.0, 0.0], [1.0, 0.0], [1.0, 0.0], [1.0, 2.0]])
    # column 0: sqrt(4/4) = 1; column 1: sqrt(4/4) = 1; but weighted per column, not pooled:
    assert abrdf_rmse(xp.asarray(M), xp.asarray(approx)) == pytest.approx(1.0)
    approx[3, 1] = 4.0   # column 1: sqrt(16/4) = 2 -> mean 1.5 (pooled RMSE would be sqrt(20/8))
    assert abrdf_rmse(xp.asarray(M), xp.asarray(approx)) == pytest.approx(1.5)


def test_relative_frobenius_and_captured_energy(xp):
    M = np.array([[3.0, 0.0], [0.0, 4.0]])
    assert relative_frobenius_error(xp.asarray(M), xp.asarray(np.zeros((2, 2)))) == pytest.approx(1.0)
    assert relative_frobenius_error(xp.asarray(M), xp.asarray(M)) == 0.0
    assert captured_energy(xp.asarray(np.array([3.0])), 25.0) == pytest.approx(9 / 25)


@pytest.mark.parametrize("angle", [1e-9, 1e-4, 0.3, math.pi / 2])
def test_largest_principal_angle_of_a_known_rotation(xp, rng, angle):
    # span(e0, e1) against span(e0, cos a e1 + sin a e2): largest angle a, even when a is tiny.
    q = random_orthonormal(rng, 20, 3)
    U1 = q[:, :2]
    U2 = np.column_stack([q[:, 0], math.cos(angle) * q[:, 1] + math.sin(angle) * q[:, 2]])
    got = largest_principal_angle(xp.asarray(U1), xp.asarray(U2))
    assert got == pytest.approx(angle, rel=1e-6, abs=tol(np.float64, 40))


def test_error_terms_add_up_to_the_whole(xp, rng):
    m, n, k = 12, 50, 3
    M = rng.standard_normal((m, n)) + 2.0
    mean = M.mean(axis=1)
    U = random_orthonormal(rng, m, k)
    S = np.array([3.0, 2.0, 1.0])
    V = random_orthonormal(rng, n, k)
    approx = reconstruct(mean, U, S, V)
    parts = [error_terms(xp.asarray(M[:, a:b]), xp.asarray(approx[:, a:b]), xp.asarray(mean))
             for a, b in [(0, 7), (7, 30), (30, 50)]]
    whole = error_terms(xp.asarray(M), xp.asarray(approx), xp.asarray(mean))
    total = parts[0] + parts[1] + parts[2]
    report, expected = total.report(), whole.report()
    for key in expected:
        assert report[key] == pytest.approx(expected[key], rel=tol(np.float64, 100))
    assert report["abrdf_rmse"] == pytest.approx(abrdf_rmse(M, approx), rel=tol(np.float64, 100))
    assert report["relative_frobenius_error"] == pytest.approx(relative_frobenius_error(M, approx))
    mse = ((M - approx) ** 2).mean()
    assert report["psnr_db"] == pytest.approx(10 * math.log10(np.abs(M).max() ** 2 / mse))
    assert report["captured_energy"] == pytest.approx(1 - ((M - approx) ** 2).sum() / ((M - mean[:, None]) ** 2).sum())
