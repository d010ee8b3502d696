"""Fixtures of the BTF data-model tests: a small direction set and a digest of a store's files."""

import hashlib
from pathlib import Path

import pytest


def _tree_digest(path) -> str:
    """SHA-256 over every file's relative path and bytes under ``path`` (or of one file)."""
    path = Path(path)
    digest = hashlib.sha256()
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    for f in files:
        digest.update(str(f.relative_to(path) if f != path else f.name).encode())
        digest.update(f.read_bytes())
    return digest.hexdigest()


@pytest.fixture
def tree_digest():
    """Hash a store before and after an operation to prove it was not touched."""
    return _tree_digest


@pytest.fixture
def small_set():
    """13 directions on three rings, down to 75 degrees (long shadows): m = 13 * 13 * 3 = 507 rows keeps
    synthetic BTFs tiny."""
    from btfdist.btf.directions import ring_set

    return ring_set([0, 40, 75], [1, 4, 8], name="test-13")
