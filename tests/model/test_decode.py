"""Decoding a selection of a compressed BTF against the full reconstruction."""

import numpy as np
import pytest

from btfdist.model.decode import decode, nearest_direction
from _helpers import decodable_dataset


@pytest.fixture
def compressed(rng):
    return decodable_dataset(rng)


def full(ds):
    return ds["mean"].values[..., None, None] + np.einsum("vlck,k,yxk->vlcyx", ds["U"].values, ds["S"].values,
                                                           ds["V"].values)


@pytest.mark.parametrize("sel", [dict(), dict(view=2, light=slice(1, 4)), dict(y=[0, 5], x=slice(None, 3)),
                                 dict(channel=1, view=[3, 0])])
def test_selection_equals_the_same_part_of_the_full_reconstruction(compressed, sel):
    got = decode(compressed, **sel)
    ref = full(compressed)
    index = tuple(np.atleast_1d(np.arange(n)[sel[d]]) if d in sel else np.arange(n)
                  for d, n in zip(("view", "light", "channel", "y", "x"), ref.shape))
    np.testing.assert_allclose(got.values, ref[np.ix_(*index)], rtol=1e-6)
    assert got.dims == ("view", "light", "channel", "y", "x")


@pytest.mark.parametrize("sel, match", [(dict(view=4), r"view 4 is out of range \[0, 4\)"),
                                        (dict(light=-1), r"light -1 is out of range \[0, 5\)"),
                                        (dict(y=slice(2, 99)), "y range 2:99 is out of range"),
                                        (dict(x=slice(5, 5)), "selects nothing")])
def test_out_of_range_queries(compressed, sel, match):
    with pytest.raises(IndexError, match=match):
        decode(compressed, **sel)


def test_nearest_direction(compressed):
    assert nearest_direction(compressed, "light", 58, 175) == 4
    with pytest.raises(ValueError, match="not on the upper hemisphere"):
        nearest_direction(compressed, "view", 120, 0)


def test_decode_refuses_what_is_not_a_compressed_btf(compressed):
    from btfdist.errors import BTFFormatError

    with pytest.raises(BTFFormatError, match=r"compressed BTF has no V; is it a `btfdist compress` output\?"):
        decode(compressed.drop_vars("V"))
    with pytest.raises(BTFFormatError, match=r"compressed S has dims \('rank',\), expected \('component',\)"):
        decode(compressed.assign(S=("rank", compressed["S"].values)))
