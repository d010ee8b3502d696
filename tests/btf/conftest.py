"""Fixtures of the BTF data-model tests: a small direction set and a digest of a store's files."""

import pytest

from _helpers import tree_hash


@pytest.fixture
def tree_digest():
    """Hash a store before and after an operation to prove it was not touched."""
    return tree_hash


@pytest.fixture
def small_set():
    """13 directions on three rings, down to 75 degrees (long shadows): m = 13 * 13 * 3 = 507 rows keeps
    synthetic BTFs tiny."""
    from btfdist.model.directions import ring_set

    return ring_set([0, 40, 75], [1, 4, 8], name="test-13")
