"""The ``synthetic`` source: seeded analytic scenes rendered as depth frames, with their exact ground truth.

    frames = open_source("synthetic", scene="hole", frames=8, noise="stereo", seed=0)

Each scene is an analytic object in the world frame (metres, +z up, centred at the origin) with an exact
distance function, so points and fused surfaces can be checked against the truth (``scene(name)``). The
cameras orbit the object looking at its centre; every pixel is ray cast, and the depth gets the noise of
the chosen sensor model, simulated from the noise-free depth (the frame's ``ground_truth``):

- stereo: the disparity d = f b / z gets Gaussian noise of ``sigma_disparity_px``, z' = f b / d'
  (pixels with d' <= 0 are dropped as 0);
- structured light: z' = z + sigma_z(z, theta) N(0, 1), Nguyen's sigma at the true incidence angle theta;
- laser: z' = z + sigma_axial (z / range) N(0, 1), i.e. ``sigma_axial_m`` along the ray;
- any other ``NoiseModel``: z' = z + sigma_depth N(0, 1) with its ``sigmas`` at the true incidence.

Only the depth is perturbed: pixel positions are exact, so the lateral sigmas are not simulated.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from fusion._validation import as_non_negative_int, as_positive_float, as_positive_int
from fusion.next_views import look_at
from ingest.backprojection import pixel_rays
from ingest.frames import DepthFrame
from ingest.noise import LaserNoise, NoiseModel, StereoNoise, StructuredLightNoise
from ingest.sources import register_source

FloatArray = NDArray[np.float64]

SCENE_NAMES = ("plane", "sphere", "box", "hole")
NOISE_NAMES = ("stereo", "structured_light", "laser")

# Camera orbit: 40 degrees from the world's +z axis, 0.9-1.1 m from the object's centre.
ORBIT_POLAR_RAD = math.radians(40.0)
ORBIT_DISTANCE_M = 1.0
ORBIT_DISTANCE_SWING_M = 0.1


class Scene(Protocol):
    """An analytic object in the world frame (metres)."""

    @property
    def name(self) -> str: ...

    @property
    def center(self) -> tuple[float, float, float]: ...

    def intersect(self, origins: FloatArray, directions: FloatArray) -> FloatArray:
        """Smallest t > 0 with origins + t directions on the surface, (N,), +inf for misses.

        origins and directions (N, 3) (or broadcastable to it); directions need not be unit vectors: t is in
        units of their length, so rays (x/z, y/z, 1) in the camera frame give the depth z.
        """
        ...

    def distance(self, points: FloatArray) -> FloatArray:
        """Exact distance (N,) from points (N, 3) to the surface: signed (negative inside) for closed solids."""
        ...

    def normal(self, points: FloatArray) -> FloatArray:
        """Unit surface normals (N, 3) at points (N, 3) on the surface (outward, or +z for plates)."""
        ...


def _rows_dot(a: FloatArray, b: FloatArray) -> FloatArray:
    result: FloatArray = np.einsum("ij,ij->i", a, b)
    return result


@dataclass(frozen=True)
class Sphere:
    """A sphere of ``radius`` metres around ``center``."""

    radius: float = 0.2
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    name: str = "sphere"

    def intersect(self, origins: FloatArray, directions: FloatArray) -> FloatArray:
        directions = np.asarray(directions, dtype=np.float64)
        offset = np.broadcast_to(np.asarray(origins, dtype=np.float64) - self.center, directions.shape)
        a = _rows_dot(directions, directions)
        half_b = _rows_dot(offset, directions)
        c = _rows_dot(offset, offset) - self.radius * self.radius
        discriminant = half_b * half_b - a * c
        hit = discriminant >= 0
        root = np.sqrt(np.where(hit, discriminant, 0.0))
        with np.errstate(divide="ignore", invalid="ignore"):
            near = (-half_b - root) / a
            far = (-half_b + root) / a
        t = np.where(near > 0, near, far)
        result: FloatArray = np.where(hit & (t > 0), t, np.inf)
        return result

    def distance(self, points: FloatArray) -> FloatArray:
        result: FloatArray = np.linalg.norm(np.asarray(points) - self.center, axis=-1) - self.radius
        return result

    def normal(self, points: FloatArray) -> FloatArray:
        offset = np.asarray(points, dtype=np.float64) - self.center
        result: FloatArray = offset / np.linalg.norm(offset, axis=-1, keepdims=True)
        return result


@dataclass(frozen=True)
class Box:
    """An axis-aligned solid box with ``half_extents`` (x, y, z) metres around ``center``."""

    half_extents: tuple[float, float, float] = (0.2, 0.15, 0.1)
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    name: str = "box"

    def intersect(self, origins: FloatArray, directions: FloatArray) -> FloatArray:
        directions = np.asarray(directions, dtype=np.float64)
        origins = np.broadcast_to(np.asarray(origins, dtype=np.float64), directions.shape)
        entry = np.full(len(directions), -np.inf)
        leave = np.full(len(directions), np.inf)
        for axis in range(3):
            low = self.center[axis] - self.half_extents[axis]
            high = self.center[axis] + self.half_extents[axis]
            origin = origins[:, axis]
            with np.errstate(divide="ignore", invalid="ignore"):
                inverse = 1.0 / directions[:, axis]
                t_low = (low - origin) * inverse
                t_high = (high - origin) * inverse
            # fmin / fmax skip the NaN of 0 * inf (a ray in a slab's plane, parallel to it).
            entry = np.fmax(entry, np.fmin(t_low, t_high))
            leave = np.fmin(leave, np.fmax(t_low, t_high))
        t = np.where(entry > 0, entry, leave)
        result: FloatArray = np.where((leave >= entry) & (t > 0), t, np.inf)
        return result

    def distance(self, points: FloatArray) -> FloatArray:
        q = np.abs(np.asarray(points, dtype=np.float64) - self.center) - self.half_extents
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
        inside = np.minimum(q.max(axis=-1), 0.0)
        result: FloatArray = outside + inside
        return result

    def normal(self, points: FloatArray) -> FloatArray:
        offset = np.asarray(points, dtype=np.float64) - self.center
        axis = np.argmax(np.abs(offset) / self.half_extents, axis=-1)
        normals = np.zeros_like(offset)
        rows = np.arange(len(offset))
        normals[rows, axis] = np.where(offset[rows, axis] >= 0, 1.0, -1.0)
        return normals


@dataclass(frozen=True)
class Plate:
    """A zero-thickness square plate in the plane z = center z, optionally with a circular hole in its middle.

    half_size: half the side (metres); hole_radius: 0 for a full plate, else < half_size.
    """

    half_size: float = 0.25
    hole_radius: float = 0.0
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    name: str = "plane"

    def __post_init__(self) -> None:
        if not (self.half_size > 0 and 0 <= self.hole_radius < self.half_size):
            raise ValueError(f"need 0 <= hole_radius < half_size, got {self.hole_radius} and {self.half_size}")

    def intersect(self, origins: FloatArray, directions: FloatArray) -> FloatArray:
        directions = np.asarray(directions, dtype=np.float64)
        offset = np.broadcast_to(np.asarray(origins, dtype=np.float64) - self.center, directions.shape)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -offset[:, 2] / directions[:, 2]
            u = offset[:, 0] + t * directions[:, 0]
            v = offset[:, 1] + t * directions[:, 1]
            on_plate = (t > 0) & (np.abs(u) <= self.half_size) & (np.abs(v) <= self.half_size)
            if self.hole_radius > 0:
                on_plate &= u * u + v * v >= self.hole_radius * self.hole_radius
        result: FloatArray = np.where(on_plate, t, np.inf)
        return result

    def distance(self, points: FloatArray) -> FloatArray:
        offset = np.asarray(points, dtype=np.float64) - self.center
        # In-plane distance to (square minus disk): the hole lies inside the square, so the nearest point of
        # the plate is on the square's outline from outside it and on the hole's rim from inside the hole.
        outside_square = np.linalg.norm(np.maximum(np.abs(offset[:, :2]) - self.half_size, 0.0), axis=-1)
        into_hole = self.hole_radius - np.linalg.norm(offset[:, :2], axis=-1)
        in_plane = np.maximum(np.maximum(outside_square, into_hole), 0.0)
        result: FloatArray = np.hypot(offset[:, 2], in_plane)
        return result

    def normal(self, points: FloatArray) -> FloatArray:
        normals = np.zeros((len(points), 3))
        normals[:, 2] = 1.0
        return normals


def scene(name: str) -> Scene:
    """The analytic object of a named scene: plane, sphere, box or hole (a plate with a circular hole)."""
    if name == "plane":
        return Plate(half_size=0.25, name="plane")
    if name == "sphere":
        return Sphere(radius=0.2)
    if name == "box":
        return Box(half_extents=(0.2, 0.15, 0.1))
    if name == "hole":
        return Plate(half_size=0.25, hole_radius=0.1, name="hole")
    raise ValueError(f"unknown synthetic scene {name!r}; known: {', '.join(SCENE_NAMES)}")


def orbit_poses(count: int, target: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> FloatArray:
    """(count, 4, 4) camera poses on a ring 40 degrees off the +z axis, 0.9-1.1 m from target, looking at it."""
    centre = np.asarray(target, dtype=np.float64)
    poses = np.empty((count, 4, 4))
    for k in range(count):
        azimuth = 2 * math.pi * k / count
        distance = ORBIT_DISTANCE_M + ORBIT_DISTANCE_SWING_M * math.cos(azimuth)
        direction = np.array(
            [
                math.sin(ORBIT_POLAR_RAD) * math.cos(azimuth),
                math.sin(ORBIT_POLAR_RAD) * math.sin(azimuth),
                math.cos(ORBIT_POLAR_RAD),
            ]
        )
        poses[k] = look_at(centre + distance * direction, centre)
    return poses


def render(
    scene_object: Scene, *, pose: FloatArray, x_over_z: FloatArray, y_over_z: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Ray cast every pixel: depth z (H, W) float64 (0 for misses) and incidence angle (H, W) rad (0 for misses).

    x_over_z, y_over_z: (H, W) normalised image coordinates, as ``pixel_rays`` gives them.
    """
    rotation, eye = pose[:3, :3], pose[:3, 3]
    rays = np.empty((x_over_z.size, 3))
    rays[:, 0] = x_over_z.ravel()
    rays[:, 1] = y_over_z.ravel()
    rays[:, 2] = 1.0
    directions = rays @ rotation.T
    t = scene_object.intersect(eye[None, :], directions)
    hit = np.flatnonzero(np.isfinite(t))
    depth = np.zeros(x_over_z.size)
    depth[hit] = t[hit]
    incidence = np.zeros(x_over_z.size)
    if len(hit):
        hit_directions = directions[hit]
        normals = scene_object.normal(eye + t[hit, None] * hit_directions)
        cosine = np.abs(_rows_dot(normals, hit_directions)) / np.linalg.norm(hit_directions, axis=1)
        incidence[hit] = np.arccos(np.minimum(cosine, 1.0))
    return depth.reshape(x_over_z.shape), incidence.reshape(x_over_z.shape)


def add_noise(
    depth: FloatArray,
    incidence: FloatArray,
    *,
    model: NoiseModel,
    focal_px: float,
    range_over_z: FloatArray,
    rng: np.random.Generator,
) -> FloatArray:
    """Noisy depth (H, W) from the true depth (H, W, 0 = no measurement) and incidence (H, W) under ``model``."""
    hit = np.flatnonzero(depth > 0)
    z = depth.ravel()[hit]
    gaussian = rng.standard_normal(len(hit))
    if isinstance(model, StereoNoise):
        fb = focal_px * model.baseline_m
        disparity = fb / z + model.sigma_disparity_px * gaussian
        noisy = np.zeros_like(z)
        positive = disparity > 0
        noisy[positive] = fb / disparity[positive]
    elif isinstance(model, LaserNoise):
        noisy = z + model.sigma_axial_m / range_over_z.ravel()[hit] * gaussian
    else:
        _, sigma_depth = model.sigmas(depth=z, incidence=incidence.ravel()[hit], focal_px=focal_px)
        noisy = z + sigma_depth * gaussian
    out = np.zeros(depth.size)
    out[hit] = np.maximum(noisy, 0.0)
    return out.reshape(depth.shape)


def noise_model(noise: NoiseModel | str) -> NoiseModel:
    """The model of a noise name (stereo, structured_light, laser) with the synthetic source's settings."""
    if isinstance(noise, str):
        if noise == "stereo":
            return StereoNoise.from_stereo_settings(baseline_m=0.075, subpixel=True, fractional_bits=3)
        if noise == "structured_light":
            return StructuredLightNoise()
        if noise == "laser":
            return LaserNoise(sigma_axial_m=0.0002, sigma_lateral_m=0.00025)
    elif callable(getattr(noise, "sigmas", None)) and isinstance(getattr(noise, "kind", None), str):
        return noise
    raise ValueError(f"unknown noise {noise!r}; known: {', '.join(NOISE_NAMES)} or a NoiseModel instance")


MAX_FRAMES = 100_000  # the orbit's poses are made up front: (frames, 4, 4) float64, 12.8 MB at this bound


class SyntheticSource:
    """Iterable of ``frames`` DepthFrames of one scene; iterating again yields the same frames (same seed).

    Attributes: scene (the analytic object), noise (the model), K (3, 3), poses (frames, 4, 4).
    """

    def __init__(
        self,
        *,
        scene_name: str,
        frames: int,
        width: int,
        height: int,
        focal_px: float,
        noise: NoiseModel,
        seed: int,
        noise_free: bool,
        fps: float,
    ) -> None:
        self.scene = scene(scene_name)
        self.noise = noise
        self.seed = seed
        self.noise_free = noise_free
        self.fps = fps
        self.width, self.height = width, height
        self.K = np.array([[focal_px, 0.0, width / 2], [0.0, focal_px, height / 2], [0.0, 0.0, 1.0]])
        self.poses = orbit_poses(frames, self.scene.center)
        self.sensor_id = f"synthetic-{scene_name}"
        self._x, self._y = pixel_rays(height=height, width=width, K=self.K)
        self._range_over_z = np.sqrt(1.0 + self._x * self._x + self._y * self._y)

    def __len__(self) -> int:
        return len(self.poses)

    def __iter__(self) -> Iterator[DepthFrame]:
        generators = np.random.default_rng(self.seed).spawn(len(self.poses))
        for seq in range(len(self.poses)):
            yield self.frame(seq, generators[seq])

    def frame(self, seq: int, rng: np.random.Generator | None = None) -> DepthFrame:
        """Frame number seq; rng defaults to the one iteration uses for it."""
        if not 0 <= seq < len(self.poses):
            raise IndexError(f"{self.sensor_id} has frames 0..{len(self.poses) - 1}, not {seq}")
        if rng is None:
            rng = np.random.default_rng(self.seed).spawn(len(self.poses))[seq]
        pose = self.poses[seq].copy()
        depth, incidence = render(self.scene, pose=pose, x_over_z=self._x, y_over_z=self._y)
        truth = depth.astype(np.float32)
        if self.noise_free:
            measured = truth.copy()
        else:
            noisy = add_noise(
                depth,
                incidence,
                model=self.noise,
                focal_px=float(self.K[0, 0]),
                range_over_z=self._range_over_z,
                rng=rng,
            )
            measured = noisy.astype(np.float32)
        return DepthFrame(
            depth=measured,
            K=self.K.copy(),
            pose=pose,
            timestamp=seq / self.fps,
            seq=seq,
            sensor_id=self.sensor_id,
            noise=self.noise,
            ground_truth=truth,
        )


@register_source("synthetic")
def open_synthetic(
    *,
    scene: str = "sphere",
    frames: int = 8,
    width: int = 640,
    height: int = 400,
    focal_px: float = 400.0,
    noise: NoiseModel | str = "stereo",
    seed: int = 0,
    noise_free: bool = False,
    fps: float = 30.0,
) -> SyntheticSource:
    """Frames of an analytic scene (plane, sphere, box, hole) seen from an orbit, with seeded sensor noise.

    K has fx = fy = focal_px and the principal point at (width / 2, height / 2). Raises ValueError naming
    the allowed values for an unknown scene or noise, or a bad size, count, focal length, seed or rate.
    """
    if scene not in SCENE_NAMES:
        raise ValueError(f"unknown synthetic scene {scene!r}; known: {', '.join(SCENE_NAMES)}")
    return SyntheticSource(
        scene_name=scene,
        frames=as_positive_int(frames, name="frames", at_most=MAX_FRAMES),
        width=as_positive_int(width, name="width"),
        height=as_positive_int(height, name="height"),
        focal_px=as_positive_float(focal_px, name="focal_px"),
        noise=noise_model(noise),
        seed=as_non_negative_int(seed, name="seed"),
        noise_free=bool(noise_free),
        fps=as_positive_float(fps, name="fps"),
    )
