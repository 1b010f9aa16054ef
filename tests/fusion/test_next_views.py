"""Next views: what a view is expected to bring, checked against the geometry and the literal gain equation."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest

from fusion import FusedCloud
from fusion.next_views import (
    EMPTY,
    SURFACE,
    UNKNOWN,
    Camera,
    NextView,
    Workspace,
    best_view_of_each,
    candidate_poses,
    look_at,
    look_at_many,
    next_best_views,
    occupancy_grid,
)
from fusion.seen_space import SeenSpace
from ingest.backprojection import frame_to_points, no_return_rays
from ingest.sources.simulated import SimulatedCamera
from ingest.sources.synthetic import scene

SPHERE_RADIUS = 0.2  # the synthetic "sphere" scene, centred at the origin


@dataclass
class Scan:
    """A fused cloud and its seen-empty layers, fed as a session feeds them: each view's points, the space before
    them, and the rays that measured nothing."""

    cloud: FusedCloud
    seen: SeenSpace
    missed: SeenSpace

    @classmethod
    def empty(cls, voxel: float, coarse: float) -> Scan:
        return cls(FusedCloud(voxel), SeenSpace(coarse), SeenSpace(coarse))

    def fuse(self, camera: SimulatedCamera, poses: list[np.ndarray]) -> None:
        for seq, pose in enumerate(poses):
            frame = camera.frame(pose, seq=seq)
            points = frame_to_points(frame)
            self.cloud.integrate(points.points, points.covariances, viewpoint=points.viewpoint)
            self.seen.carve(pose[:3, 3], points.points)
            self.missed.carve(pose[:3, 3], no_return_rays(frame, pose=pose, range_m=1.5), margin_voxels=0.0)


def constant_variance(value: float) -> Any:
    return lambda ranges, incidence: np.full(np.shape(ranges), value)


def planner_camera(camera: SimulatedCamera) -> Camera:
    return Camera(K=camera.K, width=camera.width, height=camera.height, min_range_m=0.15, max_range_m=1.5)


@pytest.fixture(scope="module")
def half_seen_sphere() -> tuple[Scan, SimulatedCamera]:
    """The sphere seen from two views on its +x side only."""
    camera = SimulatedCamera(scene("sphere"), width=320, height=240, focal_px=250.0, seed=1)
    scan = Scan.empty(0.01, 0.04)
    scan.fuse(camera, [look_at([0.7, 0.1, 0.2], [0, 0, 0]), look_at([0.7, -0.1, -0.2], [0, 0, 0])])
    return scan, camera


def plan(scan: Scan, camera: SimulatedCamera, **options: Any) -> list[NextView]:
    keys = np.concatenate([scan.seen.keys(), scan.missed.keys()])
    options = {"observation_variance": constant_variance(1e-6), **options}
    return next_best_views(scan.cloud.snapshot(), seen_empty_keys=keys, seen_voxel_m=scan.seen.voxel_size,
                           camera=planner_camera(camera), **options)  # fmt: skip


def test_the_best_views_look_at_the_side_never_seen(half_seen_sphere: tuple[Scan, SimulatedCamera]) -> None:
    cloud, camera = half_seen_sphere
    views = plan(cloud, camera, workspace=Workspace(shape="sphere", radius_m=0.7, center=(0, 0, 0)), k=3)
    assert len(views) == 3
    assert views[0].position[0] < -0.3  # the far side of the sphere from the two views taken
    assert [v.gain for v in views] == sorted((v.gain for v in views), reverse=True)
    for view in views:
        pose = view.pose
        np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-9)
        assert np.linalg.det(pose[:3, :3]) == pytest.approx(1.0)
        assert np.linalg.norm(view.position) == pytest.approx(0.7)
        forward = pose[:3, 2]
        # it looks at the object: the axis passes within a third of its radius (plus a cell) of the centre
        assert np.linalg.norm(np.cross(forward, -view.position)) <= SPHERE_RADIUS / 3 + 0.01


def test_a_view_from_the_seen_side_reveals_nothing_behind_the_surface(
    half_seen_sphere: tuple[Scan, SimulatedCamera],
) -> None:
    cloud, camera = half_seen_sphere
    seen_side = look_at([0.7, 0.0, 0.0], [0, 0, 0])
    far_side = look_at([-0.7, 0.0, 0.0], [0, 0, 0])
    views = plan(cloud, camera, candidates=np.array([seen_side, far_side]), k=2)
    by_side = {round(float(v.position[0]), 1): v for v in views}
    # the seen surface hides the sphere's back from the +x view: only the rim's unobserved space shows
    assert by_side[0.7].components["frontier"] < 0.2 * by_side[-0.7].components["frontier"]
    assert by_side[-0.7].components["frontier"] > 500  # about half a sphere's worth of cells never observed
    assert by_side[0.7].visible_cells > 500  # it sees what was fused


def test_views_are_chosen_by_joint_gain(half_seen_sphere: tuple[Scan, SimulatedCamera]) -> None:
    cloud, camera = half_seen_sphere
    far = look_at([-0.7, 0.0, 0.0], [0, 0, 0])
    side = look_at([0.0, 0.7, 0.0], [0, 0, 0])
    alone = plan(cloud, camera, candidates=np.array([side]), k=1)[0]
    views = plan(cloud, camera, candidates=np.array([far, far.copy(), side]), k=2)
    # once the far view is taken, its twin reveals nothing new: the side view comes second, for less than alone
    assert views[0].position[0] == pytest.approx(-0.7)
    assert views[1].position[1] == pytest.approx(0.7)
    assert views[1].components["frontier"] < alone.components["frontier"]
    twin = plan(cloud, camera, candidates=np.array([far, far.copy()]), k=2)
    assert twin[1].components["frontier"] < 0.05 * twin[0].components["frontier"]


def test_the_unobserved_objective_scores_by_unobserved_voxels(
    half_seen_sphere: tuple[Scan, SimulatedCamera],
) -> None:
    cloud, camera = half_seen_sphere
    views = plan(cloud, camera, workspace=Workspace(radius_m=0.7, center=(0, 0, 0)), k=2, objective="unobserved")
    for view in views:
        assert view.gain == pytest.approx(view.components["unobserved"])
    assert views[0].components["unobserved"] > 0


def test_a_view_taken_already_is_not_expected_to_reveal_anything(
    half_seen_sphere: tuple[Scan, SimulatedCamera],
) -> None:
    cloud, camera = half_seen_sphere
    far, side = look_at([-0.7, 0.0, 0.0], [0, 0, 0]), look_at([0.0, 0.7, 0.0], [0, 0, 0])
    assert plan(cloud, camera, candidates=np.array([far, side]), k=1)[0].position[0] == pytest.approx(-0.7)
    nearby = look_at([-0.7, 0.015, 0.0], [0, 0, 0.01])  # 1.5 cm away, turned 2 degrees
    chosen = plan(cloud, camera, candidates=np.array([far, side]), k=1, taken_poses=nearby[None])[0]
    assert chosen.position[1] == pytest.approx(0.7)  # the far view was taken: the side view reveals more
    fresh = plan(cloud, camera, candidates=far[None], k=1)[0]
    again = plan(cloud, camera, candidates=far[None], k=1, taken_poses=nearby[None])[0]
    assert fresh.components["frontier"] > 0 and again.components["frontier"] == 0.0
    assert again.components["unobserved"] == 0.0
    assert again.components["uncertainty"] == pytest.approx(fresh.components["uncertainty"])
    assert again.gain == pytest.approx(again.components["uncertainty"])
    # 20 degrees turned, or 5 cm away, is another view
    turned = look_at([-0.7, 0.0, 0.0], [0, 0.25, 0])
    away = look_at([-0.7, 0.05, 0.0], [0, 0, 0])
    for other in (turned, away):
        assert plan(cloud, camera, candidates=far[None], k=1, taken_poses=other[None])[0].components["frontier"] > 0
    with pytest.raises(ValueError, match="taken_poses"):
        plan(cloud, camera, candidates=far[None], k=1, taken_poses=np.full((1, 4, 4), np.nan))


def test_travel_discounts_far_views(half_seen_sphere: tuple[Scan, SimulatedCamera]) -> None:
    cloud, camera = half_seen_sphere
    here = look_at([0.7, 0.0, 0.0], [0, 0, 0])
    far = look_at([-0.7, 0.0, 0.0], [0, 0, 0])
    free = plan(cloud, camera, candidates=np.array([far]), k=1)[0]
    costly = plan(cloud, camera, candidates=np.array([far]), k=1, current_pose=here, travel_per_m=2.0)[0]
    assert costly.components["travel_m"] == pytest.approx(1.4)
    assert costly.gain == pytest.approx(free.gain * math.exp(-2.0 * 1.4))


def test_the_uncertainty_gain_is_the_literal_variance_drop() -> None:
    """One ray straight down onto a plane of cells whose noise covariance we read back: the gain is
    patch * (u(s2) - u(s2 / (1 + q))), u(s) = max(0, 1 - v^2 / 12 / s), q = m s2 / sigma_n^2, m = (v f / r)^2."""
    voxel, coarse, focal, size = 0.01, 0.04, 500.0, 10
    cloud = FusedCloud(voxel, noise_aware=False)  # normals from the cells' spread alone: the plane's, +-z
    seen = SeenSpace(coarse)
    xs, ys = np.meshgrid(np.arange(-0.2, 0.2, 0.002) + 0.0005, np.arange(-0.2, 0.2, 0.002) + 0.0005)
    plane = np.column_stack([xs.ravel(), ys.ravel(), np.full(xs.size, 0.001)])
    sigma2 = np.array([4e-4, 4e-4, 4e-4])  # the points' noise: 25 a cell, fused to 1.6e-5 each way
    cloud.integrate(plane, np.tile(np.diag(sigma2), (len(plane), 1, 1)), viewpoint=[0.0, 0.0, 1.0])
    seen.carve([0.0, 0.0, 1.0], plane)
    camera = Camera(K=np.array([[focal, 0, size / 2], [0, focal, size / 2], [0, 0, 1]]), width=size, height=size,
                    min_range_m=0.1, max_range_m=2.0)  # fmt: skip
    eye = np.array([0.005, 0.005, 0.5])
    pose = look_at(eye, eye - [0, 0, 1], up=(0, 1, 0))
    sigma_obs2 = 4e-3  # a noisy look: the cells end above v^2 / 12 = 8.3e-6 still, so both terms of the drop count
    (view,) = next_best_views(
        cloud.snapshot(), seen_empty_keys=seen.keys(), seen_voxel_m=coarse, camera=camera,
        observation_variance=constant_variance(sigma_obs2), candidates=pose[None], rays=(1, 1), k=1,
    )  # fmt: skip
    snapshot = cloud.snapshot()
    inside = np.all(np.floor(snapshot.positions / coarse) == [0, 0, 0], axis=1)  # the coarse voxel the ray hits
    zz = snapshot.covariance6[inside, 5].astype(np.float64)  # n = +-z: n^T Sigma n
    s2 = len(zz) / np.sum(1.0 / zz)  # the voxel's harmonic mean
    r = 0.5 - coarse  # the ray enters the surface's voxel through its top face, z = 0.04
    m = (voxel * focal / r) ** 2
    q = m * s2 / sigma_obs2
    patch = (size / focal) ** 2 * r * r / voxel**2

    def u(s: float) -> float:
        return max(0.0, 1.0 - voxel**2 / 12 / s)

    assert u(s2) > 0.3 and u(s2 / (1 + q)) > 0.1  # the case tests both ends of the drop

    assert view.components["frontier"] == 0.0  # the space above the plane was seen empty
    assert view.components["uncertainty"] == pytest.approx(patch * (u(s2) - u(s2 / (1 + q))), rel=1e-9)
    assert view.visible_cells == int(inside.sum())


def test_the_grid_holds_the_cells_the_space_seen_empty_and_nothing_else(
    half_seen_sphere: tuple[Scan, SimulatedCamera],
) -> None:
    scan, _camera = half_seen_sphere
    snapshot, coarse = scan.cloud.snapshot(), scan.seen.voxel_size
    grid = occupancy_grid(snapshot, seen_empty_keys=[scan.seen.slots(), scan.missed.slots()], seen_voxel_m=coarse)
    corner = np.round(grid.origin / coarse).astype(np.int64)
    # the reference: each cell's coarse voxel, its precision along its own normal from the full 3x3 covariance
    voxels: dict[tuple[int, int, int], list[tuple[float, np.ndarray]]] = {}
    for position, normal, c in zip(snapshot.positions, snapshot.normals, snapshot.covariance6, strict=True):
        sigma = np.array([[c[0], c[1], c[2]], [c[1], c[3], c[4]], [c[2], c[4], c[5]]], dtype=np.float64)
        n = normal.astype(np.float64)
        key = tuple(int(v) for v in np.floor(position / coarse).astype(np.int64) - corner)
        voxels.setdefault(key, []).append((float(n @ sigma @ n), n))  # type: ignore[arg-type]
    assert len(grid.cells) == len(voxels)
    for key, members in voxels.items():
        assert grid.state[key] == SURFACE
        j = grid.surface[key]
        assert grid.cells[j] == len(members)
        harmonic = len(members) / sum(1.0 / along for along, _ in members)
        assert grid.variance[j] == pytest.approx(harmonic, rel=1e-6)
        mean = np.sum([n for _, n in members], axis=0)
        np.testing.assert_allclose(grid.normal[j], mean / np.linalg.norm(mean), atol=1e-6)
    empty = {tuple(v) for v in np.vstack([scan.seen.voxels(), scan.missed.voxels()]) - corner}
    shape = grid.state.shape
    inside = {v for v in empty if all(0 <= v[a] < shape[a] for a in range(3))} - set(voxels)
    assert len(inside) > 1000
    expected = np.full(shape, UNKNOWN, np.int8)
    expected[tuple(np.array(sorted(inside)).T)] = EMPTY
    expected[tuple(np.array(sorted(voxels)).T)] = SURFACE
    np.testing.assert_array_equal(grid.state, expected)


def test_the_shortlist_keeps_the_views_casting_every_candidate_finds(
    half_seen_sphere: tuple[Scan, SimulatedCamera],
) -> None:
    scan, camera = half_seen_sphere
    workspace = Workspace(shape="sphere", radius_m=0.7, center=(0, 0, 0))  # 288 candidates: a shortlist of 24
    every = plan(scan, camera, workspace=workspace, k=3, shortlist=None)
    shortlisted = plan(scan, camera, workspace=workspace, k=3)
    assert shortlisted[0].gain >= 0.95 * every[0].gain
    assert sum(v.gain for v in shortlisted) >= 0.9 * sum(v.gain for v in every)
    with pytest.raises(ValueError, match="shortlist"):
        plan(scan, camera, workspace=workspace, shortlist=0)


def test_views_come_best_first_even_when_a_short_shortlist_misses_the_best(
    half_seen_sphere: tuple[Scan, SimulatedCamera],
) -> None:
    # a shortlist of 2 of 288 misses views: with seed 1 the old planner's third choice (263 cells) gained more than
    # its second (259.5); a gain only shrinks as views are chosen, so that view is the better second choice
    scan, camera = half_seen_sphere
    workspace = Workspace(shape="sphere", radius_m=0.7, center=(0, 0, 0))
    for shortlist in (1, 2, 3):
        for seed in (0, 1, 2):
            gains = [v.gain for v in plan(scan, camera, workspace=workspace, k=5, shortlist=shortlist, seed=seed)]
            assert gains == sorted(gains, reverse=True), (shortlist, seed, gains)
    views = plan(scan, camera, workspace=workspace, k=3, shortlist=2, seed=1)
    every = plan(scan, camera, workspace=workspace, k=3, shortlist=None, seed=1)
    # taken alone (nothing chosen before it), the second view gains more than the first did after the first
    alone = plan(scan, camera, candidates=np.stack([views[1].pose]), k=1, shortlist=None)[0]
    assert alone.gain >= views[1].gain
    assert views[1].gain > 265 and sum(v.gain for v in views) >= 0.95 * sum(v.gain for v in every)


def test_a_grid_built_once_plans_as_the_grid_each_query_builds(half_seen_sphere: tuple[Scan, SimulatedCamera]) -> None:
    scan, camera = half_seen_sphere
    snapshot = scan.cloud.snapshot()
    keys = np.concatenate([scan.seen.keys(), scan.missed.keys()])
    grid = occupancy_grid(snapshot, seen_empty_keys=keys, seen_voxel_m=scan.seen.voxel_size)
    state, variance = grid.state.copy(), grid.variance.copy()
    own, shared = plan(scan, camera, k=3), plan(scan, camera, k=3, grid=grid)
    assert [(v.pose.tobytes(), v.gain, v.components) for v in shared] == [
        (v.pose.tobytes(), v.gain, v.components) for v in own
    ]
    np.testing.assert_array_equal(grid.state, state)  # planning took views on copies: the grid serves again
    np.testing.assert_array_equal(grid.variance, variance)
    poses = np.stack([look_at([-0.6, 0.0, 0.1], [0, 0, 0]), look_at([0.0, -0.6, 0.1], [0, 0, 0])])
    options = dict(seen_empty_keys=keys, seen_voxel_m=scan.seen.voxel_size, camera=planner_camera(camera),
                   observation_variance=constant_variance(1e-6), candidates=poses, groups=[0, 1])  # fmt: skip
    alone, together = best_view_of_each(snapshot, **options), best_view_of_each(snapshot, grid=grid, **options)
    assert {g: v.gain for g, v in together.items()} == {g: v.gain for g, v in alone.items()}
    with pytest.raises(ValueError, match="grid"):
        plan(scan, camera, grid=grid.state)


def test_look_at_gives_rotations_towards_the_target_with_the_image_up_along_up() -> None:
    rng = np.random.default_rng(3)
    eyes, targets = rng.normal(size=(50, 3)), rng.normal(size=(50, 3))
    eyes[0], targets[0] = [0.0, 0.0, 1.0], [0.0, 0.0, 0.0]  # looking straight down the up axis
    poses = look_at_many(eyes, targets, up=(0.0, 0.0, 1.0))
    rotations = poses[:, :3, :3]
    np.testing.assert_allclose(rotations.transpose(0, 2, 1) @ rotations, np.tile(np.eye(3), (50, 1, 1)), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(rotations), 1.0, atol=1e-9)
    towards = (targets - eyes) / np.linalg.norm(targets - eyes, axis=1, keepdims=True)
    np.testing.assert_allclose(poses[:, :3, 2], towards, atol=1e-9)
    np.testing.assert_allclose(poses[:, :3, 3], eyes)
    assert (-poses[1:, 2, 1] > 0).all()  # the image's up (-y) has a positive share of world up
    np.testing.assert_allclose(look_at(eyes[5], targets[5]), poses[5])
    with pytest.raises(ValueError, match="coincide"):
        look_at([1.0, 2.0, 3.0], [1.0, 2.0, 3.0])


def test_workspaces_keep_their_shape() -> None:
    camera = Camera(K=np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]]), width=640, height=480)
    centre = np.array([0.1, -0.2, 0.3])
    hemi = candidate_poses(workspace=Workspace(shape="hemisphere", radius_m=0.8), camera=camera, center=centre,
                           object_radius_m=0.2)  # fmt: skip
    offsets = hemi[:, :3, 3] - centre
    assert (offsets[:, 2] >= -1e-9).all() and np.allclose(np.linalg.norm(offsets, axis=1), 0.8)
    ring = candidate_poses(workspace=Workspace(shape="ring", radius_m=0.8, ring_elevations_deg=(30.0,)),
                           camera=camera, center=centre, object_radius_m=0.2)  # fmt: skip
    elevation = np.degrees(np.arcsin((ring[:, 2, 3] - centre[2]) / 0.8))
    np.testing.assert_allclose(elevation, 30.0, atol=1e-9)
    fitted = candidate_poses(workspace=Workspace(), camera=camera, center=centre, object_radius_m=0.2)
    # no radius: the nearest at which the object fits the smaller half field of view
    expected = 0.2 / math.sin(math.atan(240 / 500))
    assert np.linalg.norm(fitted[:, :3, 3] - centre, axis=1) == pytest.approx(np.full(len(fitted), expected))


def test_bad_requests_are_refused_with_the_reason(half_seen_sphere: tuple[Scan, SimulatedCamera]) -> None:
    cloud, camera = half_seen_sphere
    with pytest.raises(ValueError, match="no fused cells"):
        plan(Scan.empty(0.01, 0.04), camera)
    with pytest.raises(ValueError, match="k must be"):
        plan(cloud, camera, k=0)
    with pytest.raises(ValueError, match="unknown objective"):
        plan(cloud, camera, objective="best")
    with pytest.raises(ValueError, match="unknown workspace"):
        Workspace(shape="cube")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="outside the camera's range"):
        plan(cloud, camera, workspace=Workspace(radius_m=5.0))
    with pytest.raises(ValueError, match="observation_variance"):
        plan(cloud, camera, observation_variance=constant_variance(-1.0))
