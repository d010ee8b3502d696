"""The transfer volume between workers by task prefix (issue 22: per merge level, U to every projection): the
workers' own transfer logs, with an eigenspace's true size registered for dask's sizeof."""

import numpy as np
import pytest
from dask.sizeof import sizeof
from distributed import Client, LocalCluster

import btfdist
from _helpers import low_rank_btf
from btfdist.io.stores import write_btf
from btfdist.linalg import Eigenspace
from btfdist.runtime.transfers import clear_transfers, transfers_by_prefix

#: Every prefix a compress run's data can have when it moves between workers.
PREFIXES = {"read-block", "empca-block", "merge-one", "merge-two", "merge-three", "eigenspace", "merged-basis",
            "global-mean", "project", "w", "r", "terms", "res", "r-merge-one", "r-merge-two", "error-terms",
            "residual-map", "rotate-v", "checkpoint-block", "checkpoint-merge", "node",
            # the finish: W from the scratch store into V, the prefix errors
            "array", "from-zarr", "original-from-zarr", "store-map", "prefix_task", "finalize-hlgfinalizecompute",
            # W kept in this process (btfdist.pipeline.pca.W_IN_MEMORY_BYTES): its tiles sent to V's rotation
            "concatenate"}


def test_an_eigenspace_weighs_its_arrays():
    import btfdist.graph  # noqa: F401  (registers the size)

    m, c = 300, 12
    space = Eigenspace(n=10, mean=np.zeros(m), U=np.zeros((m, c)), S=np.zeros(c), energy=np.float64(1.0))
    assert sizeof(space) == 8 * (m + m * c + c + 1) + 64


def test_transfers_by_prefix_on_two_workers(tmp_path):
    M, ds = low_rank_btf(np.random.default_rng(5))
    raw = write_btf(ds, tmp_path / "raw.zarr", tile=(4, 20))
    m = M.shape[0]
    with LocalCluster(n_workers=2, threads_per_worker=1, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        clear_transfers(client)
        out = btfdist.compress(raw, tmp_path / "c.zarr", k=4, oversample=2, client=client, block_cols=80)
        found = transfers_by_prefix(client, clear=True)
        assert transfers_by_prefix(client) == {}          # cleared
    assert out.attrs["parameters"]["n_blocks"] == 6 and out.attrs["parameters"]["one_read"]["kept"]
    assert set(found) <= PREFIXES, set(found) - PREFIXES
    # A kept block may move at this size (19 KB: the scheduler balances load instead); each counts its bytes,
    # and its row means once pass 1 centred it.
    if "read-block" in found:
        keys = found["read-block"]["keys"]
        assert found["read-block"]["bytes"] in {keys * m * 80 * 4 + j * m * 8 for j in range(keys + 1)}
    def space_bytes(c):
        return 8 * (m + m * c + c + 1) + 64

    # a block hands k + oversample = 6 components to the merges, a merge keeps 2k = 8
    for prefix, columns in (("empca-block", 6), ("merge-one", 8), ("merge-two", 8)):
        if prefix in found:
            assert found[prefix]["bytes"] == found[prefix]["keys"] * space_bytes(columns)
    if "merged-basis" in found:
        assert found["merged-basis"]["bytes"] == found["merged-basis"]["keys"] * m * 4 * 8
    assert all(t["bytes"] > 0 and t["keys"] > 0 and t["seconds"] >= 0 for t in found.values())


class _FakeClient:
    def __init__(self, logs):
        self.logs = logs

    def run(self, func, **kwargs):
        return self.logs


def test_a_transfer_of_several_keys_splits_its_time_by_size():
    token = "d41d8cd98f00b204e9800998ecf8427e"
    logs = {"w1": [{"keys": {f"merge-one-{token}-0": 300, f"global-mean-{token}": 100}, "who": "w2", "duration": 2.0}],
            "w2": [{"keys": {f"merge-one-{token}-1": 300}, "who": "w1", "duration": 1.0}]}
    found = transfers_by_prefix(_FakeClient(logs))
    assert found == {"global-mean": {"bytes": 100, "keys": 1, "seconds": pytest.approx(0.5)},
                     "merge-one": {"bytes": 600, "keys": 2, "seconds": pytest.approx(2.5)}}
