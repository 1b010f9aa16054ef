"""The seen-empty layer: voxels crossed by rays, against an exact segment-box test written here."""

from __future__ import annotations

import numpy as np
import pytest

from fusion.seen_space import EMPTY, SeenSpace


def segment_crosses_box(a: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> bool:
    """Whether the segment a -> b meets the closed box [lo, hi] (slabs)."""
    t0, t1 = 0.0, 1.0
    d = b - a
    for axis in range(3):
        if abs(d[axis]) < 1e-15:
            if not lo[axis] - 1e-12 <= a[axis] <= hi[axis] + 1e-12:
                return False
            continue
        s, e = (lo[axis] - a[axis]) / d[axis], (hi[axis] - a[axis]) / d[axis]
        s, e = min(s, e), max(s, e)
        t0, t1 = max(t0, s), min(t1, e)
    return t0 <= t1 + 1e-9


def reference_voxels(origin: np.ndarray, ends: np.ndarray, voxel: float, margin: float) -> set[tuple[int, int, int]]:
    """Every voxel any shortened segment meets, by brute force over the voxels of its bounding box."""
    out: set[tuple[int, int, int]] = set()
    for end in ends:
        length = np.linalg.norm(end - origin)
        if length <= margin * voxel:
            continue
        stop = origin + (end - origin) * (1 - margin * voxel / length)
        lo = np.floor(np.minimum(origin, stop) / voxel).astype(int)
        hi = np.floor(np.maximum(origin, stop) / voxel).astype(int)
        for ix in range(lo[0], hi[0] + 1):
            for iy in range(lo[1], hi[1] + 1):
                for iz in range(lo[2], hi[2] + 1):
                    corner = np.array([ix, iy, iz]) * voxel
                    if segment_crosses_box(origin, stop, corner, corner + voxel):
                        out.add((ix, iy, iz))
    return out


@pytest.mark.parametrize("margin", [0.0, 1.0])
def test_carved_voxels_are_the_voxels_the_segments_cross(margin: float) -> None:
    rng = np.random.default_rng(3)
    voxel = 0.05
    origin = np.array([0.013, -0.021, 0.37])
    cells = rng.choice(16**3, size=60, replace=False)  # one ray per voxel a frame's points end in: distinct ones
    ends = (np.column_stack(np.unravel_index(cells, (16, 16, 16))) - [8, 8, 14] + rng.random((60, 3))) * voxel
    space = SeenSpace(voxel, initial_capacity=16)  # grows many times on the way
    added = space.carve(origin, ends, margin_voxels=margin)
    got = {tuple(v) for v in space.voxels()}
    expected = reference_voxels(origin, ends, voxel, margin)
    assert added == len(got) == len(space)
    assert expected <= got
    # a voxel the traversal adds beyond the reference only touches a segment at a corner or an edge
    assert len(got - expected) <= 0.01 * len(expected)
    assert space.seen_empty(np.array(sorted(expected))).all()


def test_the_measured_point_and_the_voxel_before_it_stay_unseen() -> None:
    space = SeenSpace(0.1)
    space.carve([0.05, 0.05, 0.05], [[0.05, 0.05, 1.05]])  # straight up the z column, 10 voxels
    seen = space.seen_empty([[0, 0, k] for k in range(11)])
    assert seen.tolist() == [True] * 10 + [False]  # up to 1.05 - 1 voxel = 0.95: voxel 9 holds it
    space.carve([0.05, 0.05, 0.05], [[0.05, 0.05, 2.05]], margin_voxels=0.0)
    assert space.seen_empty([[0, 0, 20]]).all()


def test_bad_rays_are_refused_and_nothing_is_added() -> None:
    space = SeenSpace(0.1)
    space.carve([0, 0, 0], [[1.0, 0, 0]])
    before = space.keys()
    with pytest.raises(ValueError, match="finite"):
        space.carve([0, 0, 0], [[1.0, np.nan, 0], [0, 1.0, 0]])
    with pytest.raises(ValueError, match="margin_voxels"):
        space.carve([0, 0, 0], [[0, 1.0, 0]], margin_voxels=-1)
    np.testing.assert_array_equal(space.keys(), before)


def test_the_slots_are_the_keys_and_empty_slots_without_a_copy() -> None:
    space = SeenSpace(0.01)
    space.carve([0.0, 0.0, 0.0], np.random.default_rng(0).uniform(-0.5, 0.5, size=(200, 3)))
    slots = space.slots()
    assert not slots.flags.writeable
    used = slots[slots != EMPTY]
    assert len(used) == len(space) and len(slots) > len(space)
    np.testing.assert_array_equal(np.sort(used), space.keys())


def test_rays_are_thinned_to_max_rays_evenly() -> None:
    space = SeenSpace(0.1, max_rays=4)
    ends = np.array([[x, 5.05, 0.05] for x in np.arange(16) + 0.05])
    space.carve([0.05, 0.05, 0.05], ends, margin_voxels=0.0)
    # every 4th ray: the end voxels of rays 0, 4, 8, 12 are carved, not those of the others
    carved_ends = space.seen_empty([[10 * x, 50, 0] for x in range(16)])
    assert np.flatnonzero(carved_ends).tolist() == [0, 4, 8, 12]


def test_a_session_records_the_space_in_front_of_what_it_saw_and_where_nothing_returned() -> None:
    from fusion.next_views import look_at
    from ingest.sources.simulated import SimulatedCamera
    from ingest.sources.synthetic import scene
    from service.pipeline import ScanSession

    camera = SimulatedCamera(scene("sphere"), width=160, height=120, focal_px=120.0, seed=0)
    scan = ScanSession(voxel_size=0.01, seen_voxel_cells=4, no_return_range_m=1.0)
    eye = np.array([0.6, 0.0, 0.0])
    assert scan.add_frame(camera.frame(look_at(eye, [0.0, 0.0, 0.0]), seq=0, timestamp=0.0)).accepted
    assert scan.seen is not None and scan.missed is not None and scan.camera is not None
    on_axis = scan.seen.seen_empty([[k, 0, 0] for k in range(-5, 16)])  # x from -0.2 to 0.64 m along the view
    assert on_axis[[k + 5 for k in range(6, 15)]].all()  # between the camera and the sphere (at x = 0.2)
    assert not on_axis[: 5 + 5].any()  # the sphere's voxel and the inside and back of the sphere: never seen
    # a corner ray misses the sphere: looked along, without a return, up to 1 m
    corner = eye + np.array([-0.8, 0.3, 0.3]) / np.linalg.norm([-0.8, 0.3, 0.3]) * 0.9
    assert scan.missed.seen_empty(np.floor(corner / 0.04)[None]).all()
    assert not scan.missed.seen_empty([[5, 0, 0]]).any()  # the sphere returned there
    before = len(scan.seen)
    scan.add_frame(camera.frame(look_at([0.0, 0.6, 0.0], [0.0, 0.0, 0.0]), seq=1, timestamp=0.1))
    assert len(scan.seen) == before  # within carve_interval_s of the last carved frame: fused, not carved
    np.testing.assert_allclose(scan.camera.pose[:3, 3], [0.0, 0.6, 0.0])
    scan.add_frame(camera.frame(look_at([0.0, 0.6, 0.0], [0.0, 0.0, 0.0]), seq=2, timestamp=0.4))
    assert len(scan.seen) > before
    # the views taken: the poses of the frames carved (not the one within the interval), oldest first
    taken = scan.taken_views()
    assert taken.shape == (2, 4, 4)
    np.testing.assert_allclose(taken[:, :3, 3], [eye, [0.0, 0.6, 0.0]])
