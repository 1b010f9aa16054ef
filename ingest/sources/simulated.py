"""A simulated station's camera: any triangle mesh (PLY, OBJ, ...) rendered from requested poses with a sensor's noise.

    scene = mesh_scene("bunny.ply", box=True)       # the object, optionally in an open box that occludes it
    camera = SimulatedCamera(scene, noise="stereo")
    frame = camera.frame(pose, seq=0)               # a DepthFrame with the pose, K and the noise model
    frames = open_source("simulated", mesh="bunny.ply", poses=poses)  # the same as a source, poses (N, 4, 4)

Every pixel is ray cast against the mesh with Open3D's ``RaycastingScene`` (its BVH does in C++ what we would
otherwise write); the depth gets the sensor model's noise exactly as the ``synthetic`` source's analytic scenes
do (``ingest.sources.synthetic.add_noise``). The object is moved so that its bounding box's centre is at the
origin and its base on z = 0 (+z up); the box's floor is z = 0 and its walls rise ``wall_height`` times the
object's height around it, open at the top; a cluttered table's top is z = 0, with boxes and cylinders around the
object (``cluttered_table``).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fusion._validation import as_positive_float
from fusion.poses import check_rigid
from ingest.backprojection import pixel_rays
from ingest.frames import DepthFrame
from ingest.noise import NoiseModel
from ingest.sources import register_source
from ingest.sources.synthetic import Scene, add_noise, noise_model, render

FloatArray = NDArray[np.float64]


@dataclass(eq=False)
class MeshScene:
    """A static scene of triangles (world frame, metres) that rays can be cast against.

    vertices (V, 3), triangles (T, 3); object_triangles: how many of the first triangles are the object (the rest
    is clutter such as a box); the coverage benchmark samples only those. center: the object's centre."""

    vertices: FloatArray
    triangles: NDArray[np.int32]
    object_triangles: int
    name: str = "mesh"
    _scene: Any = field(init=False, repr=False)

    def __post_init__(self) -> None:
        import open3d as o3d  # imported here: importing ingest does not load Open3D

        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(
            o3d.core.Tensor.from_numpy(np.ascontiguousarray(self.vertices, dtype=np.float32)),
            o3d.core.Tensor.from_numpy(np.ascontiguousarray(self.triangles, dtype=np.uint32)),
        )
        corners = self.vertices[np.unique(self.triangles[: self.object_triangles])]
        self._center = 0.5 * (corners.min(axis=0) + corners.max(axis=0))

    @property
    def center(self) -> tuple[float, float, float]:
        return (float(self._center[0]), float(self._center[1]), float(self._center[2]))

    def intersect(self, origins: FloatArray, directions: FloatArray) -> FloatArray:
        """Smallest t > 0 with origins + t directions on a triangle, (N,), +inf for misses (as ``Scene``)."""
        import open3d as o3d

        directions = np.asarray(directions, dtype=np.float64)
        origins = np.broadcast_to(np.asarray(origins, dtype=np.float64), directions.shape)
        rays = np.hstack([origins, directions]).astype(np.float32)
        return np.asarray(self._scene.cast_rays(o3d.core.Tensor.from_numpy(rays))["t_hit"].numpy(), dtype=np.float64)

    def normal(self, points: FloatArray) -> FloatArray:
        """Unit normals (N, 3) of the triangles nearest the points (N, 3)."""
        import open3d as o3d

        query = o3d.core.Tensor.from_numpy(np.ascontiguousarray(points, dtype=np.float32))
        normals = self._scene.compute_closest_points(query)["primitive_normals"].numpy()
        return np.asarray(normals, dtype=np.float64)

    def distance(self, points: FloatArray) -> FloatArray:
        """Unsigned distance (N,) from points (N, 3) to the nearest triangle."""
        import open3d as o3d

        query = o3d.core.Tensor.from_numpy(np.ascontiguousarray(points, dtype=np.float32))
        return np.asarray(self._scene.compute_distance(query).numpy(), dtype=np.float64)

    def surface_samples(self, count: int, *, seed: int = 0) -> FloatArray:
        """(count, 3) points uniform in area on the object's triangles (not the clutter's)."""
        tri = self.vertices[self.triangles[: self.object_triangles]]
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        rng = np.random.default_rng(seed)
        pick = rng.choice(len(tri), size=count, p=area / area.sum())
        a, b = rng.random(count), rng.random(count)
        flip = a + b > 1
        a[flip], b[flip] = 1 - a[flip], 1 - b[flip]
        t = tri[pick]
        return np.asarray(t[:, 0] + a[:, None] * (t[:, 1] - t[:, 0]) + b[:, None] * (t[:, 2] - t[:, 0]))


def read_mesh(path: str | Path) -> tuple[FloatArray, NDArray[np.int32]]:
    """(vertices (V, 3), triangles (T, 3)) of a mesh file Open3D reads (PLY, OBJ, STL, OFF, glTF)."""
    import open3d as o3d

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"mesh {path} does not exist")
    mesh = o3d.io.read_triangle_mesh(path)
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    triangles = np.asarray(mesh.triangles, dtype=np.int32)
    if len(triangles) == 0 or not np.isfinite(vertices).all():
        raise ValueError(f"mesh {path} has no triangles (or non-finite vertices): is it a triangle mesh?")
    return vertices, triangles


def mesh_scene(
    path: str | Path,
    *,
    box: bool = False,
    table: bool = False,
    wall_height: float = 1.2,
    margin: float = 0.5,
    clutter: int = 8,
    clutter_seed: int = 0,
) -> MeshScene:
    """The mesh at ``path`` with its bounding box's centre over the origin and its base on z = 0; with ``box``,
    inside an open box (floor and four walls ``wall_height`` times the object's height, ``margin`` times its size
    away from it on each side); with ``table``, on a table among ``clutter`` boxes and cylinders
    (``cluttered_table``, laid out by ``clutter_seed``)."""
    if box and table:
        raise ValueError("a scene is either in a box or on a table, not both")
    vertices, triangles = read_mesh(path)
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    vertices = vertices - np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]])
    if not (box or table):
        return MeshScene(vertices, triangles, len(triangles), name=Path(path).stem)
    size = hi - lo
    if box:
        half = 0.5 * size[:2] + margin * size[:2].max()
        (extra_vertices, extra_triangles), _ = open_box(half_x=float(half[0]), half_y=float(half[1]),
                                                        height=float(wall_height * size[2]))  # fmt: skip
        name = f"{Path(path).stem}-in-box"
    else:
        reach = float(np.linalg.norm(vertices[:, :2], axis=1).max())
        extra_vertices, extra_triangles = cluttered_table(
            reach=reach, size=float(size[:2].max()), height=float(size[2]), items=clutter, seed=clutter_seed
        )
        name = f"{Path(path).stem}-on-table"
    return MeshScene(
        np.vstack([vertices, extra_vertices]),
        np.vstack([triangles, extra_triangles + len(vertices)]).astype(np.int32),
        len(triangles),
        name=name,
    )


def cluttered_table(
    *, reach: float, size: float, height: float, items: int = 8, seed: int = 0
) -> tuple[FloatArray, NDArray[np.int32]]:
    """(vertices, triangles) of a table top (z = 0, a square 2 (reach + size) wide around the origin) and ``items``
    closed boxes and cylinders standing on it around an object that reaches ``reach`` metres from the z axis
    (``size``: its width, ``height``: its height): one every 360 / items degrees (jittered), 0.5 to 1.3 times the
    object's height, 0.1 to 0.2 times its width in radius, their near sides 0.05 to 0.35 widths beyond its reach."""
    rng = np.random.default_rng(seed)
    half = reach + size
    parts: list[tuple[FloatArray, NDArray[np.int32]]] = [
        (np.array([[-half, -half, 0.0], [half, -half, 0.0], [half, half, 0.0], [-half, half, 0.0]]),
         np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32)),
    ]  # fmt: skip
    for i in range(max(0, int(items))):
        angle = 2 * math.pi * i / max(items, 1) + rng.uniform(-0.3, 0.3)
        radius = size * rng.uniform(0.1, 0.2)
        distance = reach + radius + size * rng.uniform(0.05, 0.35)
        centre = distance * np.array([math.cos(angle), math.sin(angle)])
        tall = height * rng.uniform(0.5, 1.3)
        if i % 2 == 0:
            parts.append(_cuboid(centre, radius / math.sqrt(2), tall, yaw=rng.uniform(0, math.pi / 2)))
        else:
            parts.append(_cylinder(centre, radius, tall))
    vertices, triangles, base = [], [], 0
    for v, t in parts:
        vertices.append(v)
        triangles.append(t + base)
        base += len(v)
    return np.vstack(vertices), np.vstack(triangles).astype(np.int32)


def _cuboid(centre: FloatArray, half: float, height: float, *, yaw: float) -> tuple[FloatArray, NDArray[np.int32]]:
    """A closed box standing on z = 0: its footprint a square of half side ``half`` turned ``yaw`` about z."""
    c, s = math.cos(yaw), math.sin(yaw)
    corners = np.array([[-half, -half], [half, -half], [half, half], [-half, half]]) @ np.array([[c, s], [-s, c]])
    ring = corners + centre
    vertices = np.vstack([np.column_stack([ring, np.zeros(4)]), np.column_stack([ring, np.full(4, height)])])
    quads = [(0, 1, 2, 3), (4, 5, 6, 7)] + [(q, (q + 1) % 4, (q + 1) % 4 + 4, q + 4) for q in range(4)]
    triangles = [(a, b, c_) for a, b, c_, _ in quads] + [(a, c_, d) for a, _, c_, d in quads]
    return vertices, np.array(triangles, dtype=np.int32)


def _cylinder(
    centre: FloatArray, radius: float, height: float, segments: int = 24
) -> tuple[FloatArray, NDArray[np.int32]]:
    """A closed cylinder standing on z = 0, its side as ``segments`` quads."""
    angles = 2 * math.pi * np.arange(segments) / segments
    ring = centre + radius * np.column_stack([np.cos(angles), np.sin(angles)])
    vertices = np.vstack(
        [
            np.column_stack([ring, np.zeros(segments)]),
            np.column_stack([ring, np.full(segments, height)]),
            [[centre[0], centre[1], 0.0], [centre[0], centre[1], height]],
        ]
    )
    bottom, top = 2 * segments, 2 * segments + 1
    triangles = []
    for q in range(segments):
        n = (q + 1) % segments
        triangles += [
            (q, n, n + segments),
            (q, n + segments, q + segments),
            (bottom, n, q),
            (top, q + segments, n + segments),
        ]
    return vertices, np.array(triangles, dtype=np.int32)


def open_box(*, half_x: float, half_y: float, height: float) -> tuple[tuple[FloatArray, NDArray[np.int32]], int]:
    """((vertices, triangles), faces) of a box's floor (z = 0) and four walls, open at the top, single-sided
    quads as two triangles each."""
    x, y, h = half_x, half_y, height
    quads: list[list[tuple[float, float, float]]] = [
        [(-x, -y, 0), (x, -y, 0), (x, y, 0), (-x, y, 0)],  # floor
        [(-x, -y, 0), (-x, -y, h), (x, -y, h), (x, -y, 0)],
        [(x, -y, 0), (x, -y, h), (x, y, h), (x, y, 0)],
        [(x, y, 0), (x, y, h), (-x, y, h), (-x, y, 0)],
        [(-x, y, 0), (-x, y, h), (-x, -y, h), (-x, -y, 0)],
    ]
    vertices = np.array([corner for quad in quads for corner in quad], dtype=np.float64)
    triangles = np.array([[4 * q, 4 * q + 1, 4 * q + 2] for q in range(5)]
                         + [[4 * q, 4 * q + 2, 4 * q + 3] for q in range(5)], dtype=np.int32)  # fmt: skip
    return (vertices, triangles), len(quads)


class SimulatedCamera:
    """A pinhole depth camera of a ``width`` x ``height`` image with focal ``focal_px`` (principal point at the
    centre) that renders ``scene`` (a ``MeshScene`` or any of the synthetic source's analytic scenes) with ``noise``
    (stereo, structured_light, laser or a NoiseModel); depths outside [min_depth_m, max_depth_m] are not measured
    (0), as a real sensor's."""

    def __init__(
        self,
        scene: Scene,
        *,
        noise: NoiseModel | str = "stereo",
        width: int = 640,
        height: int = 480,
        focal_px: float = 500.0,
        min_depth_m: float = 0.15,
        max_depth_m: float = 3.0,
        seed: int = 0,
        sensor_id: str = "simulated",
    ) -> None:
        if not (width > 0 and height > 0 and math.isfinite(focal_px) and focal_px > 0):
            raise ValueError("the simulated camera needs a positive image size and focal length")
        if not 0 <= min_depth_m < max_depth_m:
            raise ValueError(f"depth range must satisfy 0 <= min < max, got {min_depth_m}..{max_depth_m}")
        self.scene = scene
        self.noise = noise_model(noise)
        self.width, self.height = int(width), int(height)
        self.K = np.array([[focal_px, 0.0, width / 2], [0.0, focal_px, height / 2], [0.0, 0.0, 1.0]])
        self.min_depth_m, self.max_depth_m = float(min_depth_m), float(max_depth_m)
        self.sensor_id = sensor_id
        self._rng = np.random.default_rng(seed)
        self._x, self._y = pixel_rays(height=self.height, width=self.width, K=self.K)
        self._range_over_z = np.sqrt(1.0 + self._x * self._x + self._y * self._y)

    def frame(self, pose: FloatArray, *, seq: int, timestamp: float | None = None) -> DepthFrame:
        """The depth frame seen from ``pose`` (4, 4) T_world_camera (OpenCV axes), with that pose."""
        pose = np.asarray(pose, dtype=np.float64).reshape(4, 4)
        depth, incidence = render(self.scene, pose=pose, x_over_z=self._x, y_over_z=self._y)
        depth[(depth < self.min_depth_m) | (depth > self.max_depth_m)] = 0.0
        noisy = add_noise(depth, incidence, model=self.noise, focal_px=float(self.K[0, 0]),
                          range_over_z=self._range_over_z, rng=self._rng)  # fmt: skip
        return DepthFrame(
            depth=noisy.astype(np.float32),
            K=self.K.copy(),
            pose=pose.copy(),
            timestamp=float(seq) if timestamp is None else timestamp,
            seq=seq,
            sensor_id=self.sensor_id,
            noise=self.noise,
            ground_truth=depth.astype(np.float32),
        )


class SimulatedSource:
    """Iterable of the DepthFrames a ``SimulatedCamera`` sees from each of ``poses`` (N, 4, 4), in order."""

    def __init__(self, camera: SimulatedCamera, poses: FloatArray, *, fps: float) -> None:
        self.camera, self.poses, self.fps = camera, poses, fps

    def __len__(self) -> int:
        return len(self.poses)

    def __iter__(self) -> Iterator[DepthFrame]:
        for seq, pose in enumerate(self.poses):
            yield self.camera.frame(pose, seq=seq, timestamp=seq / self.fps)


@register_source("simulated")
def open_simulated(
    *,
    mesh: str | Path,
    poses: Any,
    box: bool = False,
    table: bool = False,
    noise: NoiseModel | str = "stereo",
    width: int = 640,
    height: int = 480,
    focal_px: float = 500.0,
    seed: int = 0,
    fps: float = 30.0,
) -> SimulatedSource:
    """Frames of a mesh (``mesh_scene``: optionally in an open box) seen from the requested poses (N, 4, 4)
    T_world_camera, OpenCV axes, with seeded sensor noise; ``table``: on a cluttered table. Raises ValueError
    naming a bad mesh, pose or size."""
    matrices = np.asarray(poses, dtype=np.float64)
    if matrices.ndim != 3 or matrices.shape[1:] != (4, 4) or not np.isfinite(matrices).all():
        raise ValueError(f"poses must be finite (N, 4, 4) camera-to-world matrices, got shape {matrices.shape}")
    for index, pose in enumerate(matrices):
        check_rigid(pose, f"poses[{index}]")
    camera = SimulatedCamera(mesh_scene(mesh, box=box, table=table), noise=noise, width=width, height=height,
                             focal_px=focal_px, seed=seed)  # fmt: skip
    return SimulatedSource(camera, matrices, fps=as_positive_float(fps, name="fps"))
