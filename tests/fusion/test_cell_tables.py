"""Cell tables: merging partial fused clouds is associative and commutative, and equals fusing in one cloud."""

from __future__ import annotations

import numpy as np
import pytest

from fusion import CloudSnapshot, FusedCloud
from fusion.cell_tables import (
    CellTable,
    empty_table,
    merge_tables,
    select_box,
    split_by_tile,
    table_from_arrays,
    tile_box,
)

VOXEL = 0.01


def scans(rng: np.random.Generator, count: int = 4) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Noisy patches of one wavy surface seen from different places: (points, covariances, viewpoint)."""
    out = []
    for index in range(count):
        uv = rng.uniform(-0.25, 0.25, size=(6000, 2)) + 0.04 * index
        z = 0.03 * np.sin(8 * uv[:, 0]) + rng.normal(scale=0.002, size=len(uv))
        sigma = rng.uniform(0.5e-3, 3e-3, size=len(uv))
        covariances = np.einsum("n,ij->nij", sigma**2, np.eye(3))
        out.append((np.column_stack([uv, z]), covariances, np.array([0.1 * index, 0.0, 1.0])))
    return out


def single_cloud(parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> CloudSnapshot:
    cloud = FusedCloud(VOXEL)
    for points, covariances, viewpoint in parts:
        cloud.integrate(points, covariances, viewpoint=viewpoint)
    return cloud.snapshot()


def partial_tables(parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> list[CellTable]:
    tables = []
    for order, (points, covariances, viewpoint) in enumerate(parts):
        cloud = FusedCloud(VOXEL)
        cloud.integrate(points, covariances, viewpoint=viewpoint)
        tables.append(cloud.cell_table(order=order, frame_offset=order))
    return tables


def assert_same_cloud(expected: CloudSnapshot, actual: CloudSnapshot) -> None:
    rows = np.argsort(expected.keys)
    order = np.argsort(actual.keys)
    np.testing.assert_array_equal(expected.keys[rows], actual.keys[order])
    np.testing.assert_array_equal(expected.count[rows], actual.count[order])
    np.testing.assert_array_equal(expected.last_frame[rows], actual.last_frame[order])
    # cells keep their moments about their centres in float32: a mean is exact to ~1e-7 of a cell (here < 1 nm)
    np.testing.assert_allclose(actual.positions[order], expected.positions[rows], rtol=0, atol=1e-9)
    np.testing.assert_allclose(actual.fidelity[order], expected.fidelity[rows], rtol=1e-12)
    np.testing.assert_allclose(actual.covariance6[order], expected.covariance6[rows], rtol=1e-5, atol=1e-14)
    np.testing.assert_allclose(actual.variation[order], expected.variation[rows], rtol=0, atol=1e-6)
    np.testing.assert_allclose(actual.normals[order], expected.normals[rows], rtol=0, atol=1e-5)  # sides too
    assert actual.frames == expected.frames


def test_merged_partial_tables_equal_one_cloud_fusing_everything(rng: np.random.Generator) -> None:
    parts = scans(rng)
    expected = single_cloud(parts)
    merged = merge_tables(partial_tables(parts))
    assert len(merged) == len(expected) and merged.count.sum() == sum(len(p[0]) for p in parts)
    assert_same_cloud(expected, FusedCloud.from_table(merged).snapshot())


def test_merging_is_associative_and_commutative(rng: np.random.Generator) -> None:
    a, b, c, d = partial_tables(scans(rng))
    reference = FusedCloud.from_table(merge_tables([a, b, c, d])).snapshot()
    for grouping in (
        [d, c, b, a],
        [merge_tables([a, c]), merge_tables([d, b])],
        [merge_tables([b, merge_tables([d, a])]), c],
    ):
        assert_same_cloud(reference, FusedCloud.from_table(merge_tables(grouping)).snapshot())


def test_orientation_hint_comes_from_the_lowest_order(rng: np.random.Generator) -> None:
    points = rng.uniform(-0.05, 0.05, size=(500, 3)) * [1, 1, 0.01]
    covariances = np.tile(np.eye(3) * 1e-6, (500, 1, 1))
    up, down = FusedCloud(VOXEL), FusedCloud(VOXEL)
    up.integrate(points, covariances, viewpoint=[0, 0, 1])
    down.integrate(points, covariances, viewpoint=[0, 0, -1])
    merged = merge_tables([down.cell_table(order=1), up.cell_table(order=0)])
    assert (merged.hint[:, 2] > 0.9).all() and (merged.order == 0).all()
    normals = FusedCloud.from_table(merged).snapshot().normals
    assert (normals[:, 2] > 0.9).mean() > 0.95  # the plane's normals face the first (order 0) viewpoint


def test_tiles_partition_the_table_and_boxes_select_halos(rng: np.random.Generator) -> None:
    merged = merge_tables(partial_tables(scans(rng)))
    tiles = split_by_tile(merged, tile_cells=8)
    assert len(tiles) > 20
    assert sum(len(t) for t in tiles.values()) == len(merged)
    for tile, table in tiles.items():
        lower, upper = tile_box(tile, tile_cells=8)
        assert (table.voxels >= lower).all() and (table.voxels <= upper).all()
        assert (np.diff(table.keys) > 0).all()
    rejoined = merge_tables(list(tiles.values()))
    np.testing.assert_array_equal(rejoined.keys, merged.keys)
    np.testing.assert_array_equal(rejoined.w, merged.w)
    tile = next(iter(tiles))
    lower, upper = tile_box(tile, tile_cells=8, halo=2)
    halo = select_box(merged, lower, upper)
    assert len(halo) > len(tiles[tile]) and np.isin(tiles[tile].keys, halo.keys).all()
    assert (halo.voxels >= lower).all() and (halo.voxels <= upper).all()


def test_fits_of_a_tile_with_a_halo_of_the_kernels_reach_equal_the_whole_cloud(rng: np.random.Generator) -> None:
    merged = merge_tables(partial_tables(scans(rng)))
    cloud = FusedCloud.from_table(merged)
    whole = cloud.snapshot()
    for tile, table in list(split_by_tile(merged, tile_cells=8).items())[:10]:
        lower, upper = tile_box(tile, tile_cells=8, halo=cloud.reach)
        local = FusedCloud.from_table(select_box(merged, lower, upper)).snapshot()
        mine = np.isin(local.keys, table.keys)
        rows = np.searchsorted(whole.keys, local.keys[mine])
        np.testing.assert_allclose(local.variation[mine], whole.variation[rows], atol=1e-7)
        np.testing.assert_allclose(local.local_covariance6[mine], whole.local_covariance6[rows], rtol=1e-6)
        np.testing.assert_allclose(local.normals[mine], whole.normals[rows], atol=1e-6)


def test_a_cloud_rebuilt_from_its_table_goes_on_integrating_like_the_original(rng: np.random.Generator) -> None:
    first, second, *_ = scans(rng)
    original = FusedCloud(VOXEL)
    original.integrate(first[0], first[1], viewpoint=first[2])
    rebuilt = FusedCloud.from_table(original.cell_table())
    for cloud in (original, rebuilt):
        cloud.integrate(second[0], second[1], viewpoint=second[2])
    assert_same_cloud(original.snapshot(), rebuilt.snapshot())


def test_bad_tables_are_refused_with_the_problem_named() -> None:
    good = empty_table(VOXEL)
    assert len(merge_tables([good, good])) == 0
    with pytest.raises(ValueError, match="at least one table"):
        merge_tables([])
    with pytest.raises(ValueError, match="voxel sizes"):
        merge_tables([good, empty_table(0.02)])
    arrays = {**good.arrays(), "keys": np.array([3, 2]), "count": np.ones(2), "w": np.ones(2), "w2": np.ones(2)}
    arrays |= {"s1": np.zeros((2, 3)), "omega": np.zeros((2, 6)), "last_frame": np.zeros(2), "hint": np.zeros((2, 3))}
    arrays |= {"order": np.zeros(2), "m2": np.zeros((2, 6))}
    with pytest.raises(ValueError, match="not sorted and unique"):
        table_from_arrays(arrays, voxel_size=VOXEL)
    with pytest.raises(ValueError, match="second moments"):  # a table from before cells kept their scatter
        table_from_arrays({k: v for k, v in arrays.items() if k != "m2"}, voxel_size=VOXEL)
    with pytest.raises(ValueError, match="lacks the arrays \\['hint'\\]"):
        table_from_arrays({k: v for k, v in arrays.items() if k != "hint"}, voxel_size=VOXEL)
    with pytest.raises(ValueError, match="'s1' has shape"):
        table_from_arrays({**arrays, "keys": np.array([2, 3]), "s1": np.zeros((2, 2))}, voxel_size=VOXEL)
    with pytest.raises(ValueError, match="weights must be finite and positive"):
        table_from_arrays({**arrays, "keys": np.array([2, 3]), "w": np.array([1.0, 0.0])}, voxel_size=VOXEL)
    with pytest.raises(ValueError, match="tile_cells must be a positive integer"):
        tile_box((0, 0, 0), tile_cells=0)
