"""The --gpu path: dask-cuda workers with CuPy blocks (runs only on a GPU machine with dask-cuda)."""

import numpy as np
import pytest

from _reference import rounding_factor, sine_angle, tol
from btfdist.btf.layout import write_btf
from btfdist.linalg import block_pca
from test_api import low_rank_btf

pytestmark = pytest.mark.gpu


@pytest.mark.parametrize("visible", ["0", "0,0"])   # one worker; two workers sharing the one GPU
def test_compress_on_local_cuda_cluster_matches_numpy(tmp_path, rng, visible):
    dask_cuda = pytest.importorskip("dask_cuda")
    from distributed import Client

    import btfdist

    M, ds = low_rank_btf(rng)
    raw = write_btf(ds, tmp_path / "raw.zarr", tile=(4, 20))
    with dask_cuda.LocalCUDACluster(CUDA_VISIBLE_DEVICES=visible, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        assert len(client.scheduler_info()["workers"]) == len(visible.split(","))
        out = btfdist.compress(raw, tmp_path / "c.zarr", k=6, client=client, block_cols=160)
    assert out.attrs["parameters"]["backend"] == "cupy"
    m, n = M.shape
    ref = block_pca(M, 6, block_cols=160)
    bound = tol(np.float32, rounding_factor(m, n), np.abs(M).max())
    np.testing.assert_allclose(out.S.values, ref.S, rtol=0, atol=bound)
    assert sine_angle(out.U.values.reshape(m, 6), ref.U) <= bound / 0.1
