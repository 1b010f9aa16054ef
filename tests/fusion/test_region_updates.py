"""Regions updated as the cloud grows (``update_regions``): the same regions and ids as a fresh query, relabelling
only the cubes where something changed; regions cut along a fixed grid of cubes and joined across its faces."""

from __future__ import annotations

import dataclasses

import numba
import numpy as np
import pytest

from fusion import FusedCloud, RegionState, update_regions
from fusion.fused_cloud import CloudSnapshot
from fusion.regions import Region, low_confidence_regions
from ingest import frame_to_points, open_source
from ingest.backprojection import PointSet
from ingest.sample_data import DEFAULT_RECORDING, sample_path

VOXEL = 0.01


def _described(regions: tuple[Region, ...] | list[Region]) -> list[tuple[object, ...]]:
    """Everything a region says, bit for bit, in rank order."""
    return [
        (
            r.id, r.kind, r.cells.tobytes(), r.keys.tobytes(), r.cell_count, r.area_m2, r.mean_confidence, r.gain,
            r.centroid.tobytes(), r.normal.tobytes(), r.bbox_min.tobytes(), r.bbox_max.tobytes(),
        )
        for r in regions
    ]  # fmt: skip


def _cubes(snapshot: CloudSnapshot, edge_m: float) -> np.ndarray:
    """(N, 3) the grid cube of each cell, from its voxel coordinates."""
    edge = int(np.floor(edge_m / snapshot.voxel_size + 1e-9))
    return np.floor_divide(snapshot.voxels, edge)


def _cells_to_relabel(before: CloudSnapshot, after: CloudSnapshot, edge_m: float) -> int:
    """Cells in the cubes that hold a cell added or changed since ``before``, or lie within one voxel of one."""
    n = len(before)
    changed = np.ones(len(after), bool)
    changed[:n] = (
        (before.count != after.count[:n])
        | (before.variation != after.variation[:n])
        | (before.fidelity != after.fidelity[:n])
        | np.any(before.positions != after.positions[:n], axis=1)
        | np.any(before.normals != after.normals[:n], axis=1)
    )
    edge = int(np.floor(edge_m / after.voxel_size + 1e-9))
    voxels = np.unique(after.voxels[changed], axis=0)

    def code(cubes: np.ndarray) -> np.ndarray:
        return np.asarray((cubes[:, 0] + 4096) * 8192**2 + (cubes[:, 1] + 4096) * 8192 + cubes[:, 2] + 4096)

    offsets = np.array(np.meshgrid([-1, 0, 1], [-1, 0, 1], [-1, 0, 1])).reshape(3, -1).T
    dirty = np.unique(np.concatenate([code(np.floor_divide(voxels + offset, edge)) for offset in offsets]))
    return int(np.isin(code(_cubes(after, edge_m)), dirty).sum())


@pytest.fixture(scope="module")
def recording_points() -> list[PointSet]:
    frames = list(open_source("recording", path=sample_path(DEFAULT_RECORDING)))[:6]
    return [frame_to_points(frame, max_depth_m=4.0) for frame in frames]


def test_updated_regions_are_a_fresh_querys_after_every_frame_of_a_recording(recording_points: list[PointSet]) -> None:
    cloud = FusedCloud(VOXEL)
    state: RegionState | None = None
    previous: list[Region] = []
    before: CloudSnapshot | None = None
    for k, points in enumerate(recording_points):
        cloud.integrate(points.points, points.covariances, viewpoint=points.viewpoint)
        for refresh in (False, True):  # a live read (the cells as of the last refresh), then a full one
            snapshot = cloud.snapshot(refresh=refresh)
            state = update_regions(snapshot, state)
            fresh = low_confidence_regions(snapshot, previous=previous)
            assert _described(state.regions) == _described(fresh), (k, refresh)
            assert len(state.regions) > 10 or len(snapshot) == 0  # a live read before the first refresh: none
            if before is not None:
                assert state.relabelled_cells == _cells_to_relabel(before, snapshot, 0.5)
            previous, before = list(state.regions), snapshot
    assert state is not None and state.cells == cloud.cells


def test_the_same_snapshot_again_relabels_nothing_and_gives_the_same_regions(recording_points: list[PointSet]) -> None:
    cloud = FusedCloud(VOXEL)
    for points in recording_points[:2]:
        cloud.integrate(points.points, points.covariances, viewpoint=points.viewpoint)
    snapshot = cloud.snapshot()
    state = update_regions(snapshot)
    assert state.relabelled_cells == len(snapshot) == state.cells
    again = update_regions(snapshot, state)
    assert again.relabelled_cells == 0
    assert again.regions == state.regions  # the same objects


def _plate(*, hole: tuple[float, float, float], extra: np.ndarray | None = None) -> FusedCloud:
    """A level plate (x 0.2..0.8 m, y 0.05..0.45 m, z 3 mm) sampled every 2 mm, with a circular hole (x, y, r);
    ``extra``: more points, fused after."""
    step = 0.002
    x, y = np.meshgrid(np.arange(0.2, 0.8, step) + step / 4, np.arange(0.05, 0.45, step) + step / 4)
    xy = np.c_[x.ravel(), y.ravel()]
    xy = xy[np.hypot(xy[:, 0] - hole[0], xy[:, 1] - hole[1]) > hole[2]]
    points = np.c_[xy, np.full(len(xy), 0.003)]
    cloud = FusedCloud(VOXEL)
    covariance = np.eye(3) * 0.0003**2
    cloud.integrate(points, np.broadcast_to(covariance, (len(points), 3, 3)), viewpoint=[0.5, 0.25, 1.0])
    if extra is not None:
        cloud.integrate(extra, np.broadcast_to(covariance, (len(extra), 3, 3)), viewpoint=[0.5, 0.25, 1.0])
    return cloud


def test_regions_across_a_cubes_face_are_those_of_no_grid_and_a_wide_edge_is_cut_along_the_grid() -> None:
    snapshot = _plate(hole=(0.5, 0.25, 0.05)).snapshot()  # the face x = 0.5 m runs through the hole
    sparse = [r for r in update_regions(snapshot).regions if r.kind == "sparse"]
    uncut = [r for r in low_confidence_regions(snapshot, max_extent_m=None) if r.kind == "sparse"]
    centre = np.array([0.5, 0.25])

    def near_hole(regions: list[Region]) -> list[Region]:
        distance = [np.hypot(*(snapshot.positions[r.cells, :2] - centre).T) for r in regions]
        return [r for r, d in zip(regions, distance, strict=True) if d.max() < 0.05 + 2.5 * VOXEL]

    ring = near_hole(sparse)
    assert [r.cells.tobytes() for r in ring] == [r.cells.tobytes() for r in near_hole(uncut)]  # as if no grid
    assert sum(r.cell_count for r in ring) > 20
    x = snapshot.positions[ring[0].cells, 0]
    assert x.min() < 0.47 and x.max() > 0.53  # joined across the face
    # the outer edge (0.6 m wide) is cut at x = 0.5 m: no region is wider than a cube, none crosses that face
    edge = [r for r in sparse if np.hypot(*(snapshot.positions[r.cells, :2] - centre).T).min() > 0.1]
    assert len(edge) >= 2 and sum(r.cell_count for r in edge) > 150
    for region in edge:
        assert np.all(region.bbox_max - region.bbox_min <= 0.5)
        cubes = _cubes(snapshot, 0.5)[region.cells]
        assert len(np.unique(cubes, axis=0)) == 1


def test_a_change_in_one_cube_relabels_it_and_what_lies_within_a_voxel_and_keeps_the_other_regions() -> None:
    hole = (0.65, 0.3, 0.04)
    cloud = _plate(hole=hole)
    before = cloud.snapshot()
    state = update_regions(before)
    rng = np.random.default_rng(3)
    patch = np.c_[rng.uniform(0.3, 0.4, 500), rng.uniform(0.2, 0.3, 500), np.full(500, 0.004)]  # x < 0.5 only
    cloud.integrate(patch, np.broadcast_to(np.eye(3) * 0.0003**2, (500, 3, 3)), viewpoint=[0.35, 0.25, 1.0])
    after = cloud.snapshot()
    updated = update_regions(after, state)
    expected = _cells_to_relabel(before, after, 0.5)
    in_low_cube = int(np.sum(_cubes(after, 0.5)[:, 0] == 0))
    assert updated.relabelled_cells == expected and 0 < expected <= in_low_cube < len(after)
    assert _described(updated.regions) == _described(low_confidence_regions(after, previous=list(state.regions)))
    # the regions of the other cube (the hole's rim, that half of the outer edge) are the first query's objects
    beyond = [r for r in state.regions if r.bbox_min[0] > 0.5 + VOXEL]
    assert len(beyond) >= 2 and {r.kind for r in beyond} == {"sparse"}
    assert all(any(r is kept for kept in updated.regions) for r in beyond)


def test_a_state_of_another_cloud_or_other_parameters_relabels_everything_and_keeps_matching_ids() -> None:
    first = _plate(hole=(0.5, 0.25, 0.05)).snapshot()
    other = _plate(hole=(0.3, 0.25, 0.05)).snapshot()  # other cells at the same indices
    state = update_regions(first)
    switched = update_regions(other, state)
    assert switched.relabelled_cells == len(other)
    assert _described(switched.regions) == _described(low_confidence_regions(other, previous=list(state.regions)))
    finer = update_regions(first, state, min_cells=10)
    assert finer.relabelled_cells == len(first)
    assert _described(finer.regions) == _described(
        low_confidence_regions(first, previous=list(state.regions), min_cells=10)
    )


def test_moving_one_cell_changes_only_its_cubes_regions() -> None:
    snapshot = _plate(hole=(0.5, 0.25, 0.05)).snapshot()
    state = update_regions(snapshot)
    positions = snapshot.positions.copy()
    index = int(np.argmin(np.abs(positions[:, 0] - 0.25) + np.abs(positions[:, 1] - 0.25)))  # mid-cube, x < 0.5
    positions[index, 2] += 0.002
    moved = dataclasses.replace(snapshot, positions=positions)
    updated = update_regions(moved, state)
    assert updated.relabelled_cells == int(np.sum(_cubes(snapshot, 0.5)[:, 0] == 0))
    assert _described(updated.regions) == _described(low_confidence_regions(moved, previous=list(state.regions)))


def test_a_bad_state_is_refused_by_name() -> None:
    snapshot = _plate(hole=(0.5, 0.25, 0.05)).snapshot()
    with pytest.raises(ValueError, match="state"):
        update_regions(snapshot, list(update_regions(snapshot).regions))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="snapshot"):
        update_regions(np.zeros((3, 3)))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="max_extent_m"):
        update_regions(snapshot, max_extent_m=-1.0)


def test_ids_matched_by_shared_cells_are_those_matched_by_shared_keys(recording_points: list[PointSet]) -> None:
    cloud = FusedCloud(VOXEL)
    for points in recording_points[:3]:
        cloud.integrate(points.points, points.covariances, viewpoint=points.viewpoint)
    previous = low_confidence_regions(cloud.snapshot())
    for points in recording_points[3:]:
        cloud.integrate(points.points, points.covariances, viewpoint=points.viewpoint)
    snapshot = cloud.snapshot()
    # an earlier snapshot's regions: their cells still hold their keys, and matching goes by cells
    by_cells = low_confidence_regions(snapshot, previous=previous)
    # the same regions with cells that say nothing (past the snapshot's end): only their keys can match them
    unplaced = [dataclasses.replace(r, cells=r.cells + len(snapshot)) for r in previous]
    by_keys = low_confidence_regions(snapshot, previous=unplaced)
    assert [r.id for r in by_cells] == [r.id for r in by_keys]
    carried = {r.id for r in by_cells} & {r.id for r in previous}
    assert 10 < len(carried) < len(by_cells)  # some regions kept their ids, others got fresh ones


def test_the_regions_do_not_depend_on_the_number_of_threads(recording_points: list[PointSet]) -> None:
    cloud = FusedCloud(VOXEL)
    for points in recording_points:
        cloud.integrate(points.points, points.covariances, viewpoint=points.viewpoint)
    snapshot = cloud.snapshot()
    threads = numba.get_num_threads()
    numba.set_num_threads(1)  # the labelling then joins cells in one run, in order: the serial union-find
    try:
        serial = low_confidence_regions(snapshot)
    finally:
        numba.set_num_threads(threads)
    assert len(serial) > 10
    assert _described(low_confidence_regions(snapshot)) == _described(serial)
