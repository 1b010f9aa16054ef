"""The simulated station's camera: a mesh rendered with Open3D's ray casting against the analytic scene it
approximates, and the scenes it builds."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from fusion.next_views import look_at
from ingest.sources.simulated import MeshScene, SimulatedCamera, cluttered_table, mesh_scene, read_mesh
from ingest.sources.synthetic import scene


def sphere_mesh(path: Path, radius: float = 0.2) -> Path:
    mesh = o3d.geometry.TriangleMesh.create_sphere(radius=radius, resolution=120)
    assert o3d.io.write_triangle_mesh(str(path), mesh)
    return path


def test_a_mesh_sphere_renders_as_the_analytic_sphere(tmp_path: Path) -> None:
    vertices, triangles = read_mesh(sphere_mesh(tmp_path / "sphere.ply"))
    mesh = MeshScene(vertices, triangles, len(triangles))
    pose = look_at([0.5, 0.3, 0.4], [0.0, 0.0, 0.0])
    from_mesh = SimulatedCamera(mesh, width=160, height=120, focal_px=150.0).frame(pose, seq=0)
    analytic = SimulatedCamera(scene("sphere"), width=160, height=120, focal_px=150.0).frame(pose, seq=0)
    assert from_mesh.ground_truth is not None and analytic.ground_truth is not None
    hit = analytic.ground_truth > 0
    inner = hit & (np.abs(from_mesh.ground_truth - analytic.ground_truth) < 0.01)  # away from the silhouette
    assert inner.sum() > 0.97 * hit.sum()
    # the facets lie inside the sphere, at most r (1 - cos(pi / 120)) = 0.07 mm from it along a ray (more at grazing)
    assert np.median(from_mesh.ground_truth[inner] - analytic.ground_truth[inner]) == pytest.approx(0.0, abs=1e-4)
    # the measured depth is the truth with the stereo model's noise: sigma = z^2 sigma_d / (f b)
    noise = from_mesh.noise
    both = (from_mesh.depth > 0) & hit
    z = from_mesh.ground_truth[both]
    sigma = z**2 * noise.sigma_disparity_px / (150.0 * noise.baseline_m)  # type: ignore[attr-defined]
    scaled = (from_mesh.depth[both] - z) / sigma
    assert np.std(scaled) == pytest.approx(1.0, abs=0.05)
    np.testing.assert_allclose(from_mesh.pose, pose)


def test_normals_and_samples_lie_on_the_mesh(tmp_path: Path) -> None:
    vertices, triangles = read_mesh(sphere_mesh(tmp_path / "sphere.ply"))
    mesh = MeshScene(vertices, triangles, len(triangles))
    samples = mesh.surface_samples(4000, seed=1)
    assert np.abs(np.linalg.norm(samples, axis=1) - 0.2).max() < 2e-4
    assert np.abs(samples.mean(axis=0)).max() < 0.01  # uniform in area: the centroid is the centre
    normals = mesh.normal(samples)
    np.testing.assert_allclose(np.abs(np.sum(normals * samples / 0.2, axis=1)), 1.0, atol=1e-3)
    assert mesh.distance(np.array([[0.0, 0.0, 0.5]]))[0] == pytest.approx(0.3, abs=1e-3)


def test_a_scene_stands_its_object_on_the_floor_of_an_open_box(tmp_path: Path) -> None:
    path = sphere_mesh(tmp_path / "sphere.ply", radius=0.1)
    alone = mesh_scene(path)
    boxed = mesh_scene(path, box=True)
    assert alone.vertices[:, 2].min() == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(alone.center, [0.0, 0.0, 0.1], atol=1e-6)
    assert boxed.object_triangles == len(alone.triangles) and len(boxed.triangles) == len(alone.triangles) + 10
    walls = boxed.vertices[len(alone.vertices) :]
    assert walls[:, 2].max() == pytest.approx(1.2 * 0.2) and walls[:, 2].min() == 0.0
    # a camera level with the object outside the box sees a wall, not the object; from above it sees the object
    side = SimulatedCamera(boxed, width=40, height=30, focal_px=40.0).frame(look_at([0.6, 0, 0.1], [0, 0, 0.1]), seq=0)
    assert side.ground_truth is not None and side.ground_truth[15, 20] == pytest.approx(0.6 - 0.2, abs=1e-3)
    top = SimulatedCamera(boxed, width=40, height=30, focal_px=40.0).frame(
        look_at([0.0, 0.0, 0.6], [0, 0, 0.1], up=(0, 1, 0)), seq=0
    )
    assert top.ground_truth is not None and top.ground_truth[15, 20] == pytest.approx(0.6 - 0.2, abs=2e-3)
    # only the object's triangles are sampled for coverage
    assert boxed.surface_samples(500)[:, 2].max() <= 0.2 + 1e-9


def test_a_cluttered_table_stands_boxes_and_cylinders_around_the_object(tmp_path: Path) -> None:
    path = sphere_mesh(tmp_path / "sphere.ply", radius=0.1)
    alone = mesh_scene(path)
    table = mesh_scene(path, table=True, clutter=6, clutter_seed=3)
    vertices, triangles = cluttered_table(reach=0.1, size=0.2, height=0.2, items=6, seed=3)
    assert table.object_triangles == len(alone.triangles)
    assert len(table.triangles) == len(alone.triangles) + len(triangles)
    np.testing.assert_allclose(table.vertices[len(alone.vertices) :], vertices, atol=1e-4)  # the ball's reach
    top, items = vertices[:4], vertices[4:]
    assert np.all(top[:, 2] == 0.0) and np.abs(top[:, :2]).max() == pytest.approx(0.1 + 0.2)
    # every item stands on the table, outside the ball's reach, 0.5 to 1.3 times its height
    assert items[:, 2].min() == 0.0 and np.linalg.norm(items[:, :2], axis=1).min() > 0.1
    clutter = MeshScene(vertices, triangles, len(triangles))
    groups = np.split(np.arange(len(items)), np.cumsum([8, 50, 8, 50, 8]))  # a box's 8 vertices, a cylinder's 50
    for group in groups:
        centre = items[group].mean(axis=0)  # over its footprint's centre, half its height up
        assert 0.5 * 0.2 <= items[group, 2].max() <= 1.3 * 0.2
        # cast level with its middle from the ball's centre outwards, it meets the item's near side first
        direction = np.array([centre[0], centre[1], 0.0]) / np.linalg.norm(centre[:2])
        t = clutter.intersect(np.array([[0.0, 0.0, centre[2]]]), direction[None])[0]
        assert 0.1 < t < np.linalg.norm(centre[:2])
    # a camera low over the table behind an item sees the item in front of the ball
    first = items[groups[0]].mean(axis=0)
    eye = np.array([first[0], first[1], 0.0]) * 3.0 + [0.0, 0.0, 0.05]
    frame = SimulatedCamera(table, width=40, height=30, focal_px=40.0).frame(look_at(eye, [0.0, 0.0, 0.05]), seq=0)
    assert frame.ground_truth is not None
    assert 0 < frame.ground_truth[15, 20] < np.linalg.norm(eye[:2]) - 0.1 - 1e-3  # nearer than the ball
    with pytest.raises(ValueError, match="either in a box or on a table"):
        mesh_scene(path, box=True, table=True)


def test_what_is_not_a_mesh_is_refused_by_name(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="does not exist"):
        read_mesh(tmp_path / "none.ply")
    (tmp_path / "points.ply").write_text("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n"
                                         "property float y\nproperty float z\nend_header\n0 0 0\n")  # fmt: skip
    with pytest.raises(ValueError, match="no triangles"):
        read_mesh(tmp_path / "points.ply")
    with pytest.raises(ValueError, match="depth range"):
        SimulatedCamera(mesh_scene(sphere_mesh(tmp_path / "s.ply")), min_depth_m=2.0, max_depth_m=1.0)


def test_the_simulated_source_yields_a_frame_per_requested_pose(tmp_path: Path) -> None:
    from ingest import open_source

    poses = np.array([look_at([0.6, 0, 0.3], [0, 0, 0.1]), look_at([0, -0.6, 0.3], [0, 0, 0.1])])
    source = open_source("simulated", mesh=sphere_mesh(tmp_path / "s.ply", radius=0.1), poses=poses, width=80,
                         height=60, focal_px=70.0, fps=10.0)  # fmt: skip
    frames = list(source)
    assert len(source) == 2 and [f.seq for f in frames] == [0, 1] and [f.timestamp for f in frames] == [0.0, 0.1]
    for frame, pose in zip(frames, poses, strict=True):
        np.testing.assert_allclose(frame.pose, pose)
        assert frame.depth.shape == (60, 80) and (frame.depth > 0).mean() > 0.05  # the ball, 0.1 m across
    bad = poses.copy()
    bad[1, :3, :3] *= 2.0
    with pytest.raises(ValueError, match=r"poses\[1\]"):
        open_source("simulated", mesh=tmp_path / "s.ply", poses=bad)
    with pytest.raises(ValueError, match=r"\(N, 4, 4\)"):
        open_source("simulated", mesh=tmp_path / "s.ply", poses=np.eye(4))
