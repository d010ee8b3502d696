"""A method registered by another package is resolved, checked and run like the built-in ones: the front door
only looks it up (btfdist.methods.registry), its options join the one table, and the pipeline it calls is
the one every method uses."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from distributed import Client, LocalCluster

import btfdist
from _helpers import low_rank_btf
from btfdist.config import OPTIONS, Option
from btfdist.errors import ConfigError
from btfdist.methods import METHODS, Method, register_method, unregister_method
from btfdist.pipeline.pca import run_pca


@dataclasses.dataclass(frozen=True)
class ShiftOptions:
    """The plug-in's own option: a constant added to the data before the factorization."""

    shift: float = 0.0

    @classmethod
    def from_values(cls, values):
        return cls(values["shift"])

    def for_matrix(self, m, n, k):
        return self


def _run(inputs, options, client, *, progress=False, pause_timeout=None):
    """Factorize data + shift with the shared pipeline: the mean moves by the shift, U and S do not."""
    shifted = inputs.with_dataset(inputs.ds.assign(btf=inputs.ds["btf"] + options.method_options.shift))
    fac = run_pca(shifted, options.replace(method="pca", method_options=None), client)
    return fac


@pytest.fixture(scope="module")
def client():
    with LocalCluster(n_workers=1, threads_per_worker=2, processes=False, dashboard_address=None) as cluster, \
            Client(cluster) as c:
        yield c


@pytest.fixture
def plugin():
    method = register_method(Method(
        "shifted-pca", run=_run, summary=lambda ds, out, as_json=False: "", options=ShiftOptions,
        option_specs={"shift": Option(float, default=0.0, help="Added to the data first.")},
        needs="method='shifted-pca'", description="a shifted PCA"))
    yield method
    unregister_method("shifted-pca")
    assert "shift" not in OPTIONS["compress"]


def test_a_registered_method_runs_through_the_front_door(plugin, client, rng):
    M, ds = low_rank_btf(rng)
    plain = btfdist.compress(ds, k=3, client=client, block_cols=160)
    fac = btfdist.compress(ds, k=3, client=client, block_cols=160, method="shifted-pca", shift=2.0)
    m = M.shape[0]
    np.testing.assert_allclose(fac.mean, plain["mean"].values.reshape(m) + 2.0, rtol=0, atol=1e-5)
    np.testing.assert_allclose(fac.S, plain["S"].values, rtol=1e-5)


def test_its_options_are_checked_by_the_table_and_belong_to_it(plugin, rng):
    _, ds = low_rank_btf(rng)
    with pytest.raises(ConfigError, match="compress.shift must be float"):
        btfdist.compress(ds, k=3, client=object(), method="shifted-pca", shift="a lot")
    with pytest.raises(ValueError, match="shift needs method='shifted-pca'"):
        btfdist.compress(ds, k=3, client=object(), shift=2.0)


def test_a_second_method_of_the_same_name_or_option_is_refused(plugin):
    with pytest.raises(ValueError, match="registered already"):
        register_method(dataclasses.replace(plugin))
    with pytest.raises(ValueError, match="exists already"):
        register_method(Method("other", run=_run, summary=plugin.summary,
                               option_specs={"k": Option(int, default=1)}))
    assert "other" not in METHODS


def test_an_unknown_method_lists_the_known_ones(rng):
    _, ds = low_rank_btf(rng)
    with pytest.raises(ValueError, match="method must be one of localpca, pca, per-channel"):
        btfdist.compress(ds, k=3, client=object(), method="svd")
