"""The --gpu path: dask-cuda workers with CuPy blocks (runs only on a GPU machine with dask-cuda)."""

import numpy as np
import pytest

from _reference import rounding_factor, sine_angle, tol
from btfdist.io.stores import write_btf
from btfdist.linalg import block_pca
from _helpers import low_rank_btf

pytestmark = pytest.mark.gpu


def _check(M, out):
    assert out.attrs["parameters"]["backend"] == "cupy"
    m, n = M.shape
    ref = block_pca(M, 6, block_cols=160)
    bound = tol(np.float32, rounding_factor(m, n), np.abs(M).max())
    np.testing.assert_allclose(out.S.values, ref.S, rtol=0, atol=bound)
    assert sine_angle(out.U.values.reshape(m, 6), ref.U) <= bound / 0.1


def test_compress_on_local_cuda_cluster_matches_numpy(tmp_path, rng):
    dask_cuda = pytest.importorskip("dask_cuda")
    from distributed import Client

    import btfdist

    M, ds = low_rank_btf(rng)
    raw = write_btf(ds, tmp_path / "raw.zarr", tile=(4, 20))
    with dask_cuda.LocalCUDACluster(dashboard_address=None) as cluster, Client(cluster) as client:
        out = btfdist.compress(raw, tmp_path / "c.zarr", k=6, client=client, block_cols=160)
    _check(M, out)


def test_two_workers_sharing_one_gpu(tmp_path, rng):
    # dask-cuda refuses CUDA_VISIBLE_DEVICES="0,0"; two plain worker processes both see device 0.
    pytest.importorskip("cupy")
    from distributed import Client, LocalCluster

    import btfdist

    M, ds = low_rank_btf(rng)
    raw = write_btf(ds, tmp_path / "raw.zarr", tile=(4, 20))
    with LocalCluster(n_workers=2, threads_per_worker=1, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        out = btfdist.compress(raw, tmp_path / "c.zarr", k=6, client=client, block_cols=160, backend="cupy")
    _check(M, out)
