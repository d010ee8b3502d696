"""Direction sets: the shipped samplings' exact layout, conversions with known answers, round trips."""

import numpy as np
import pytest

from btfdist.model.directions import (UBO2003, UBO2014, DirectionSet, direction_set, from_parabolic, from_vectors,
                                      ring_set, to_parabolic, to_vectors)

S2 = np.sqrt(0.5)


def _rings(dirset):
    thetas, counts = np.unique(dirset.theta, return_counts=True)
    return thetas.tolist(), counts.tolist()


def test_ubo2003_layout():
    assert len(UBO2003) == 81
    assert _rings(UBO2003) == ([0, 15, 30, 45, 60, 75], [1, 6, 12, 18, 20, 24])
    ring = UBO2003.phi[UBO2003.theta == 60]
    np.testing.assert_array_equal(ring, np.arange(20) * 18.0)  # phi_k = k * 360 / 20
    assert UBO2003.name == "ubo2003-81"


def test_ubo2014_layout():
    assert len(UBO2014) == 151
    assert _rings(UBO2014) == ([0, 11, 23.5, 30, 37.5, 45, 52.5, 60, 67.5, 75],
                               [1, 6, 12, 12, 12, 18, 18, 24, 24, 24])
    assert np.all((UBO2014.phi >= -180) & (UBO2014.phi < 180))
    # 11 degrees: offset 15, step 60 -> 15, 75, 135, 195 -> -165, 255 -> -105, 315 -> -45
    np.testing.assert_allclose(UBO2014.phi[UBO2014.theta == 11], [15, 75, 135, -165, -105, -45])
    # 52.5 degrees: offset 7.5, step 20; the wrap sends 187.5 to -172.5
    ring = UBO2014.phi[UBO2014.theta == 52.5]
    assert ring[0] == 7.5 and ring[1] == 27.5 and ring[9] == -172.5
    # 67.5 degrees: offset 7.5, step 15
    assert UBO2014.phi[UBO2014.theta == 67.5][:2].tolist() == [7.5, 22.5]
    assert UBO2014.phi[UBO2014.theta == 75][:2].tolist() == [0.0, 15.0]


@pytest.mark.parametrize("dirset", [UBO2003, UBO2014], ids=lambda d: d.name)
def test_directions_distinct_and_unit(dirset):
    v = dirset.vectors()
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, rtol=0, atol=1e-15)
    gram = v @ v.T - 2 * np.eye(len(dirset))
    assert gram.max() < 1 - 1e-6  # no direction appears twice


def test_known_vectors():
    np.testing.assert_allclose(to_vectors(0, 0), [0, 0, 1], atol=1e-16)
    np.testing.assert_allclose(to_vectors(90, 0), [1, 0, 0], atol=1e-16)
    np.testing.assert_allclose(to_vectors(90, 90), [0, 1, 0], atol=1e-16)
    np.testing.assert_allclose(to_vectors(45, 180), [-S2, 0, S2], atol=1e-15)
    np.testing.assert_allclose(to_vectors(60, -90), [0, -np.sqrt(3) / 2, 0.5], atol=1e-15)


def test_vector_round_trip():
    theta, phi = from_vectors(UBO2014.vectors())
    np.testing.assert_allclose(theta, UBO2014.theta, atol=1e-12)
    off_pole = UBO2014.theta > 0
    dphi = (phi - UBO2014.phi + 180) % 360 - 180
    np.testing.assert_allclose(dphi[off_pole], 0, atol=1e-11)
    assert from_vectors([0, 0, 2.0]) == (0.0, 0.0)  # not unit, at the pole


def test_parabolic_known_and_round_trip():
    np.testing.assert_allclose(to_parabolic(0, 0), [0, 0], atol=1e-16)
    np.testing.assert_allclose(to_parabolic(90, 0), [1, 0], atol=1e-15)
    np.testing.assert_allclose(to_parabolic(90, 90), [0, 1], atol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(to_parabolic(60, 33)), np.tan(np.deg2rad(30)), rtol=1e-15)
    theta, phi = from_parabolic(UBO2003.parabolic())
    np.testing.assert_allclose(theta, UBO2003.theta, atol=1e-12)
    dphi = (phi - UBO2003.phi + 180) % 360 - 180
    np.testing.assert_allclose(dphi[UBO2003.theta > 0], 0, atol=1e-11)
    with pytest.raises(ValueError, match="unit disc"):
        from_parabolic([0.8, 0.8])


def test_direction_set_lookup():
    assert direction_set("ubo2003") is UBO2003
    assert direction_set("UBO2014-151") is UBO2014
    assert direction_set(UBO2003) is UBO2003
    custom = direction_set([0, 45], [0, 90], name="two")
    assert len(custom) == 2 and custom.name == "two"
    with pytest.raises(ValueError, match="unknown direction set 'ubo2000'"):
        direction_set("ubo2000")
    with pytest.raises(ValueError, match="needs both theta and phi"):
        direction_set([0, 45])


@pytest.mark.parametrize("theta, phi, message", [
    ([0, 45], [0], "2 theta values but 1 phi"),                    # length mismatch
    ([], [], "no directions"),                                     # empty
    ([0, np.nan], [0, 0], r"theta\[1\] is nan"),                    # non-finite theta
    ([0, 30], [0, np.inf], r"phi\[1\] is inf"),                     # non-finite phi
    ([0, 95], [0, 0], r"theta\[1\] = 95.0 is outside \[0, 90\]"),   # below the horizon
    ([-1, 10], [0, 0], r"theta\[0\] = -1.0 is outside"),            # negative elevation
    ([10, 10], [0, 400], r"phi\[1\] = 400.0 is outside"),           # azimuth out of range
    ([[0, 1]], [[0, 1]], "must be 1-D"),                            # wrong shape
])
def test_custom_set_validation(theta, phi, message):
    with pytest.raises(ValueError, match=message):
        DirectionSet(theta, phi)


def test_ring_set_validation_and_immutability():
    ring = ring_set([0, 30], [1, 4])
    assert ring.phi.tolist() == [0, 0, 90, 180, 270]
    with pytest.raises(ValueError):
        ring.theta[0] = 5.0  # read-only: a shared set cannot be changed under another user
    with pytest.raises(ValueError, match="positive integers"):
        ring_set([0, 30], [1, 0])
    with pytest.raises(ValueError, match="same length"):
        ring_set([0, 30], [1])
