"""write_lowrank: a store that writes its chunk files itself still gets every coordinate (its metadata-only
write path), and its data is what the factors say."""

import numpy as np

import btfdist
from btfdist.synth.lowrank import spiral_directions, write_lowrank


def test_lowrank_store_opens_with_its_directions_and_finite_data(tmp_path):
    path = write_lowrank(tmp_path / "lr.zarr", size=16, directions=6, rank=3, tile=(8, 8), backend="numpy")
    ds = btfdist.open_btf(path)
    theta, phi = spiral_directions(6)
    np.testing.assert_array_equal(ds["view_theta"].values, theta)
    np.testing.assert_array_equal(ds["light_phi"].values, phi)
    data = ds["btf"].values
    assert data.shape == (6, 6, 3, 16, 16) and np.isfinite(data).all() and data.std() > 0
    # rank 3 plus noise around a mean: the centred matrix's 4th singular value is far below the 3rd
    M = data.reshape(-1, 256).astype(np.float64)
    s = np.linalg.svd(M - M.mean(axis=1, keepdims=True), compute_uv=False)
    assert s[3] < 0.2 * s[2]
