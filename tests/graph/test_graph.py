"""The Dask graphs: block planning, task names, shared inputs, and that building them computes nothing."""

import contextlib

import dask
import dask.array as da
import numpy as np
import pytest
from dask.utils import key_split

from _reference import matrix_with_spectrum, rounding_factor, sine_angle, tol
from btfdist.graph import build_fit, build_projection, plan_blocks, rotate_store
from btfdist.graph.blocks import block_grid
from btfdist.linalg import block_pca, finish_projection, leading_basis


@contextlib.contextmanager
def raise_if_dask_computes():
    """Fail the test if anything is computed (the idea of xarray's test helper of that name)."""
    def scheduler(dsk, keys, **kwargs):
        raise AssertionError("building the graph computed something")

    with dask.config.set(scheduler=scheduler):
        yield


@pytest.mark.parametrize("y_chunks, x_chunks, max_cols, expected", [
    # whole image rows, grouped while they fit
    ((2, 2, 2, 1), (8,), 32, [(0, 4, 0, 8), (4, 7, 0, 8)]),
    # one band already too wide: each band cut into the same x groups
    ((2, 2), (4, 4, 4), 16, [(0, 2, 0, 8), (0, 2, 8, 12), (2, 4, 0, 8), (2, 4, 8, 12)]),
    # a chunk larger than the budget is still one whole block (never half a chunk)
    ((4,), (10,), 5, [(0, 4, 0, 10)]),
])
def test_plan_blocks(y_chunks, x_chunks, max_cols, expected):
    blocks = plan_blocks(y_chunks, x_chunks, max_cols)
    assert [(b.y.start, b.y.stop, b.x.start, b.x.stop) for b in blocks] == expected
    assert sum(b.n_columns for b in blocks) == sum(y_chunks) * sum(x_chunks)
    assert [b.index for b in blocks] == list(range(len(blocks)))
    grid = block_grid(blocks)
    assert sum(len(row) for row in grid) == len(blocks)


def _best_largest_block(rows, groups):
    """The least largest block over every split of a sequence of chunk rows into at most ``groups``
    contiguous blocks (brute force)."""
    from itertools import combinations

    best = sum(rows)
    for g in range(1, min(groups, len(rows)) + 1):
        for cuts in combinations(range(1, len(rows)), g - 1):
            edges = (0, *cuts, len(rows))
            best = min(best, max(sum(rows[a:b]) for a, b in zip(edges, edges[1:])))
    return best


@pytest.mark.parametrize("rows, threads", [
    ((20, 20, 20, 4), 2), ((20, 20, 20, 4), 3), ((7, 1, 1, 1, 7, 3), 2), ((5, 5, 5, 5, 5), 2),
    ((3, 9, 2, 2, 8, 1, 4), 3), ((64,), 4), ((1,) * 9, 4),
])
def test_balanced_width_is_the_least_largest_block_for_the_threads(rows, threads):
    from btfdist.graph.blocks import balanced_block_columns

    nx = 8
    cols = balanced_block_columns(rows, (nx,), 10_000, threads)
    blocks = plan_blocks(rows, (nx,), cols)
    assert len(blocks) <= max(threads, 1)
    assert max(b.n_columns for b in blocks) == _best_largest_block(rows, threads) * nx
    # where memory caps the width, the count the cap needs is kept and the blocks are as even as it allows
    cap = max(rows) * nx
    capped = plan_blocks(rows, (nx,), balanced_block_columns(rows, (nx,), cap, threads))
    assert len(capped) <= max(threads, len(plan_blocks(rows, (nx,), cap)))
    assert max(b.n_columns for b in capped) == cap


def make_cube(rng, m=30, ny=12, nx=10, chunks=(3, 10)):
    M, *_ = matrix_with_spectrum(rng, m, ny * nx, np.logspace(1, -1, 5), mean=rng.uniform(1, 2, m),
                                 dtype=np.float64)
    return M, da.from_array(M.reshape(m, ny, nx), chunks=(m, *chunks))


def test_building_computes_nothing_and_names_tasks(rng):
    M, cube = make_cube(rng)
    blocks = plan_blocks(cube.chunks[1], cube.chunks[2], 60)
    with raise_if_dask_computes():
        fit = build_fit(cube, blocks, (2, 5, 3), k=4, dtype=np.float64, oversample=0, iters=15)
        W, R, terms = build_projection(cube, blocks, np.zeros(30), np.eye(30)[:, :4], dtype=np.float64)
        V = rotate_store(W, np.eye(4))
    prefixes = {key_split(k) for k in dict(fit.__dask_graph__())}
    assert {"empca-block", "merge-one", "eigenspace"} <= prefixes
    graph = dict(dask.base.collections_to_expr([W, R, terms]).__dask_graph__())
    names = {key_split(k) for k in graph}
    assert {"project", "global-mean", "merged-basis"} <= names
    # U and the mean are one key each, shared by every projection task, not copied into them.
    assert sum(key_split(k) == "merged-basis" for k in graph) == 1
    assert sum(key_split(k) == "project" for k in graph) == len(blocks)
    assert V.shape == (12, 10, 4)
    assert {key_split(k) for k in dict(V.__dask_graph__())} >= {"rotate-v"}


def test_merge_tasks_are_named_by_their_level(rng):
    # 5 blocks, two children per merge: level one merges (0,1) and (2,3) while 4 passes up; level two merges
    # the two results (4 passes up again); level three merges that with block 4.
    M, cube = make_cube(rng, ny=10, nx=10, chunks=(2, 10))
    blocks = plan_blocks(cube.chunks[1], cube.chunks[2], 20)
    assert len(blocks) == 5
    fit = build_fit(cube, blocks, (2, 5, 3), k=2, dtype=np.float64, oversample=0, iters=15)
    counts = {}
    for key in dict(fit.__dask_graph__()):
        counts[key_split(key)] = counts.get(key_split(key), 0) + 1
    assert {p: n for p, n in counts.items() if p.startswith("merge")} == {"merge-one": 2, "merge-two": 1,
                                                                          "merge-three": 1}
    assert counts["empca-block"] == 5
    W, R, _ = build_projection(cube, blocks, np.zeros(30), np.eye(30)[:, :2], dtype=np.float64)
    other = rotate_store(W, 2 * np.eye(2))
    assert set(dict(rotate_store(W, np.eye(2)).__dask_graph__())).isdisjoint(
        k for k in dict(other.__dask_graph__()) if key_split(k) == "rotate-v"), "two rotations share keys"


def test_level_words():
    from btfdist.graph.compress import level_word

    assert [level_word(n) for n in (1, 2, 13, 20, 21, 47)] == ["one", "two", "thirteen", "twenty", "twenty-one",
                                                              "forty-seven"]
    assert key_split(f"merge-{level_word(47)}-0123456789abcdef0123456789abcdef-3") == "merge-forty-seven"


def test_graph_passes_equal_in_memory_block_pca(rng):
    M, cube = make_cube(rng)
    blocks = plan_blocks(cube.chunks[1], cube.chunks[2], 30)
    with dask.config.set(scheduler="sync"):
        root = build_fit(cube, blocks, (2, 5, 3), k=5, dtype=np.float64, oversample=0, iters=15).compute()
        u = leading_basis(root, 5)
        W, R, terms = build_projection(cube, blocks, root.mean, u, dtype=np.float64)
        W, R, terms = dask.compute(W, R, terms)
    final = finish_projection(R, u, np.sqrt(terms.data_sq), np.float64)
    V = rotate_store(da.from_array(W), final.rotation).compute().reshape(-1, 5)
    ref = block_pca(M, 5, n_blocks=len(blocks))
    bound = tol(np.float64, rounding_factor(*M.shape), 10)
    np.testing.assert_allclose(final.S, ref.S, rtol=0, atol=bound)
    assert sine_angle(final.U, ref.U) <= bound / 0.1
    np.testing.assert_allclose(V, ref.V, atol=bound / 0.01)
    np.testing.assert_allclose(root.mean, M.mean(axis=1), rtol=tol(np.float64, 16))


@pytest.mark.parametrize("dtype, m, row_shape, bad, message", [
    # float64: the separate scan; row 17 = view 1, light 0, channel 2 for row_shape (2, 5, 3)
    (np.float64, 30, (2, 5, 3), [(17, 7, 3, np.nan)],
     r"contains 1 non-finite value\(s\); the first is NaN at view 1, light 0, channel 2, texel y=7, x=3"),
    # float32: checked in the centring's sweep (linalg.empca.centre_rows), a slab of rows at a time: a NaN in
    # row 70 (view 2, light 4, channel 0 for (4, 5, 5)) and an Inf in row 90, past the first slab, both counted
    (np.float32, 100, (4, 5, 5), [(70, 7, 3, np.nan), (90, 8, 1, np.inf)],
     r"contains 2 non-finite value\(s\); the first is NaN at view 2, light 4, channel 0, texel y=7, x=3"),
], ids=["float64", "float32-past-the-first-slab"])
def test_nan_is_named_by_view_light_channel_and_texel(rng, monkeypatch, dtype, m, row_shape, bad, message):
    from btfdist.linalg import empca

    monkeypatch.setattr(empca, "SLAB_BYTES", 32 * 8 * 30)   # slabs of 32 rows of the 30-texel blocks
    cube_np = rng.uniform(0.1, 1.0, (m, 12, 10)).astype(dtype)
    for row, y, x, value in bad:
        cube_np[row, y, x] = value
    cube = da.from_array(cube_np, chunks=(m, 3, 10))
    blocks = plan_blocks(cube.chunks[1], cube.chunks[2], 30)
    with dask.config.set(scheduler="sync"), pytest.raises(
            ValueError, match=r"block 2 \(y 6:9, x 0:10\) " + message):
        build_fit(cube, blocks, row_shape, k=3, dtype=dtype, oversample=0, iters=2).compute()


@pytest.mark.parametrize("to_disk", [True, False])
def test_pass_two_runs_each_projection_once(tmp_path, rng, to_disk):
    """W (stored), R and the error terms come from the same project task: computing them together must run it
    once per block (graph optimization once fused copies of it into W's graph, reading every block twice)."""
    from distributed import Client, LocalCluster

    from btfdist import profiling
    from btfdist.api import compress
    from btfdist.model.layout import make_dataset
    from btfdist.io.stores import write_btf

    data = rng.uniform(0.1, 1.0, (3, 4, 3, 12, 6)).astype(np.float32)
    ds = make_dataset(data, np.linspace(0, 60, 3), np.zeros(3), np.linspace(0, 75, 4), np.linspace(-90, 90, 4))
    raw = write_btf(ds, tmp_path / "raw.zarr", tile=(3, 6))
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        profiling.enable()
        try:
            profiling.snapshot(reset=True)
            out = compress(raw, tmp_path / "out.zarr" if to_disk else None, k=2, block_cols=18, client=client)
            stages = profiling.snapshot(reset=True)
        finally:
            profiling.enable(False)
    n_blocks = out.attrs["parameters"]["n_blocks"]
    assert n_blocks == 4
    assert stages["EM-PCA"]["count"] == n_blocks
    assert stages["projection"]["count"] == n_blocks
    reads = 1 if out.attrs["parameters"]["one_read"]["kept"] else 2   # blocks kept in memory: read once
    assert stages["read block"]["count"] == reads * n_blocks     # the data is read twice at most, not three times


def test_profiling_is_off_by_default():
    from btfdist import profiling

    profiling.snapshot(reset=True)
    with profiling.stage("anything"):
        pass
    assert profiling.snapshot() == {}


@pytest.mark.gpu
def test_tf32_switch_changes_float32_products_and_back():
    import cupy

    from btfdist.graph.compress import set_tf32

    a = cupy.random.RandomState(0).standard_normal((512, 512), dtype=cupy.float32)
    b = cupy.random.RandomState(1).standard_normal((512, 512), dtype=cupy.float32)
    exact = a.astype(cupy.float64) @ b.astype(cupy.float64)
    try:
        set_tf32(False)
        fp32 = a @ b
        set_tf32(True)
        tf32 = a @ b
        set_tf32(False)
        again = a @ b
    finally:
        set_tf32(False)
    err = lambda x: float(cupy.linalg.norm(x - exact) / cupy.linalg.norm(exact))  # noqa: E731
    # float32 products land near sqrt(n) eps32 ~ 1e-6 relative; TF32 rounds inputs to 10 mantissa bits (~1e-3).
    assert err(fp32) < 1e-5 < err(tf32) < 1e-2
    assert cupy.array_equal(fp32, again)
