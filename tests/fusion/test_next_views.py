"""Next views: what a view is expected to bring, checked against the geometry and the literal gain equation."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest

from fusion import FusedCloud
from fusion.next_views import Camera, NextView, Workspace, candidate_poses, look_at, next_best_views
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
