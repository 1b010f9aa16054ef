"""Where to scan next: candidate views ranked by the information a new frame from them is expected to bring.

The fused cloud and its seen-empty layer (``fusion.seen_space``) are put on one coarse voxel grid over the
volume of interest (the surface seen so far, a few voxels around it): each voxel holds surface (fused cells),
was seen empty, or was never observed. Candidate views lie in the station's workspace (a sphere or hemisphere
around the object, a turntable ring, or free space around it) and look at the object; each is scored by casting
a grid of its rays through the voxels (exact traversal) up to the sensor's range:

- a ray that reaches surface first observes it, at range r (where the ray enters the surface's voxel) and
  incidence theta (to the voxel's mean normal), where the sensor measures (range
  and incidence within its limits); each cell it covers gets m = (v f / r)^2 cos(theta) new samples of variance
  sigma_n^2(r, theta) along the normal (the sensor's noise model, Omega of Sec. 2 projected on the normal), so its
  positional variance sigma_c^2 (n^T Sigma n of the fused position, ``CloudSnapshot.covariance6``) becomes
  sigma_c^2 / (1 + q), q = m sigma_c^2 / sigma_n^2. A cell's uncertainty is u = max(0, 1 - (v^2 / 12) / sigma_c^2):
  1 for a cell never measured, 0 once it is known as well as the cell size resolves it (v^2 / 12 is the variance
  of a point uniform in the cell; measuring such a cell again refines what the cloud cannot show). Its drop,
  summed over the cells, is the *uncertainty* gain, in cells;
- a ray that enters never-observed space first reveals the patch it meets there (surface or empty): the
  *frontier* gain, the patch's area in cells; beyond it the ray goes on with visibility halved per unobserved
  voxel (unobserved space is occupied with probability 1/2), so surface behind counts less;
- a view far from the current one costs travel: the sum is multiplied by exp(-travel_per_m * distance);
- a view taken already (within ``TAKEN_DISTANCE_M`` and ``TAKEN_ANGLE_DEG`` of one of ``taken_poses``) revealed
  what it could: the frontier it is predicted to see there is what the sensor could not measure from it (grazing
  incidence, a gap the grid cannot show), so it counts only its uncertainty gain.

The best ``k`` views are chosen greedily by their joint gain: after each choice the voxels it reveals count as
observed and the cells it sees as measured once more; a ray of a later view stops at a voxel a chosen view reveals
(what lies there, surface or empty, is that view's gain). With more candidates than ``SHORTLIST``, each choice
scores them all with ``COARSE_RAYS`` times fewer rays each way and casts the best ``SHORTLIST`` in full (the
same views as casting all in full on the tests' half-seen sphere, in a third of the time on 1 M cells; a view
the rough scores missed that a later choice finds gaining more than an earlier one is cast in full at every
choice, and the choice starts again, so that the views still come best first); else
every candidate is cast in full, lazily (a gain only shrinks as views are chosen, so a view is rescored only when
it reaches the top). ``objective="unobserved"`` scores instead by the unobserved voxels a view sees (each
weighted by its visibility, as above): the volumetric information gain of Isler et al. 2016, "An information gain
formulation for active volumetric 3D reconstruction" (ICRA), and Delmerico et al. 2018 (Autonomous Robots 42),
kept as the reference planner of the benchmark.

Everything is a pure function of the arrays it is given.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numba import njit, prange
from numpy.typing import ArrayLike, NDArray

from fusion import _cells
from fusion._validation import as_positive_float, as_positive_int
from fusion.fused_cloud import CloudSnapshot, SurfaceView

FloatArray = NDArray[np.float64]

UNKNOWN, EMPTY, SURFACE, REVEALED = 0, 1, 2, 3  # grid states; REVEALED: first seen by a chosen view
WORKSPACES = ("sphere", "hemisphere", "ring", "free")
OBJECTIVES = ("information", "unobserved")
PAD_VOXELS = 2  # the volume of interest reaches this many voxels beyond the surface seen
MAX_GRID_VOXELS = 1 << 25  # 32 M voxels (~200 MB of grids): a finer one asks for a coarser seen-empty layer
UNOBSERVED_VISIBILITY = 0.5  # a ray's visibility is multiplied by it at each unobserved voxel it crosses
_RANGE_BINS, _ANGLE_BINS = 64, 16
_KEY_MASK, _KEY_OFFSET = _cells._MASK, _cells._OFFSET  # the packing of voxel keys (``_cells.pack``)

TAKEN_DISTANCE_M, TAKEN_ANGLE_DEG = 0.02, 10.0  # a candidate this near a view taken (and as turned) is taken
SHORTLIST = 24  # candidates cast in full after a first ranking with COARSE_RAYS fewer rays each way
COARSE_RAYS = 4
# packed voxel keys seen empty: one array, or several (e.g. ``SeenSpace.slots()`` of each layer; -1 skipped)
SeenKeys = NDArray[np.int64] | Sequence[NDArray[np.int64]]
# observation variance along the surface normal, metres^2, of ranges (N,) metres and incidences (N,) radians
ObservationVariance = Callable[[FloatArray, FloatArray], FloatArray]


@dataclass(frozen=True)
class Camera:
    """The sensor views are planned for: intrinsics K (3, 3) of a width x height image (OpenCV axes), the range
    it measures in (metres) and the largest incidence it measures at (degrees from the surface normal)."""

    K: FloatArray
    width: int
    height: int
    min_range_m: float = 0.2
    max_range_m: float = 4.0
    max_incidence_deg: float = 75.0

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=np.float64)
        if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError("camera K must be a finite (3, 3) matrix with positive focal lengths")
        as_positive_int(self.width, name="width")
        as_positive_int(self.height, name="height")
        if not 0 <= self.min_range_m < self.max_range_m or not math.isfinite(self.max_range_m):
            raise ValueError(
                f"camera range must satisfy 0 <= min < max < inf, got {self.min_range_m}..{self.max_range_m}"
            )
        if not 0 < self.max_incidence_deg < 90:
            raise ValueError(f"max_incidence_deg must be in (0, 90), got {self.max_incidence_deg}")

    @property
    def half_fov_rad(self) -> float:
        """The smaller half field of view (horizontal or vertical)."""
        return min(math.atan(self.width / 2 / self.K[0, 0]), math.atan(self.height / 2 / self.K[1, 1]))


@dataclass(frozen=True)
class Workspace:
    """Where the camera may go. shape: sphere (around the object), hemisphere (its half on the +up side), ring (a
    turntable's: circles at ``ring_elevations_deg`` above the plane normal to up) or free (spheres of several radii
    in the sensor's range). center: the object's centre (None: the centre of the surface seen). radius_m: distance
    from the centre (None: the nearest at which the object fits the field of view, within the sensor's range).
    positions: candidate positions (sphere, hemisphere, free; the ring uses them over its circles).
    object_radius_m: the object lies within this distance of the centre: only what a view reveals or measures
    there counts (what lies beyond still occludes); None: all the surface seen so far is the object."""

    shape: Literal["sphere", "hemisphere", "ring", "free"] = "sphere"
    center: tuple[float, float, float] | None = None
    radius_m: float | None = None
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    ring_elevations_deg: tuple[float, ...] = (20.0, 50.0)
    positions: int = 96
    object_radius_m: float | None = None

    def __post_init__(self) -> None:
        if self.shape not in WORKSPACES:
            raise ValueError(f"unknown workspace {self.shape!r}; known: {', '.join(WORKSPACES)}")
        if self.radius_m is not None:
            as_positive_float(self.radius_m, name="radius_m")
        if self.object_radius_m is not None:
            as_positive_float(self.object_radius_m, name="object_radius_m")
        as_positive_int(self.positions, name="positions", at_most=10_000)
        if not np.linalg.norm(self.up) > 0:
            raise ValueError("workspace up must be a non-zero vector")


@dataclass(frozen=True, eq=False)
class NextView:
    """A suggested view: pose (4, 4) camera-to-world (OpenCV axes: z forward, y down), position (3,) and target
    (3,) in metres; gain: its score (its share of the joint gain of the views before it, travel included);
    components: uncertainty and frontier (cells), unobserved (voxels), travel_m and travel_factor; visible_cells:
    fused cells in the surface voxels its rays reach with at most one unobserved voxel before them."""

    pose: FloatArray
    position: FloatArray
    target: FloatArray
    gain: float
    components: dict[str, float] = field(default_factory=dict)
    visible_cells: int = 0


@dataclass(frozen=True, eq=False)
class OccupancyGrid:
    """What ``occupancy_grid`` gives: the surface seen and the space around it on a grid of coarse voxels; build
    it once and pass it as ``grid=`` to several queries of the same cloud (planning copies what it changes)."""

    state: NDArray[np.int8]  # (X, Y, Z)
    surface: NDArray[np.int32]  # (X, Y, Z) index into the surface arrays where the state is SURFACE, else unset
    variance: FloatArray  # (S,) harmonic mean of the positional variances of the voxel's cells along the normal, m^2
    normal: FloatArray  # (S, 3) unit
    cells: NDArray[np.int32]  # (S,)
    origin: FloatArray  # (3,) world position of voxel (0, 0, 0)'s corner
    voxel: float
    center: FloatArray
    radius: float


def look_at(eye: ArrayLike, target: ArrayLike, up: ArrayLike = (0.0, 0.0, 1.0)) -> FloatArray:
    """T_world_camera (4, 4) of an OpenCV camera (x right, y down, z forward) at eye (3,) looking at target (3,),
    its image's up towards ``up`` (another axis when the view is along it)."""
    eye_v = np.asarray(eye, dtype=np.float64).reshape(1, 3)
    return np.asarray(look_at_many(eye_v, np.asarray(target, dtype=np.float64).reshape(1, 3), up)[0])


def look_at_many(eyes: ArrayLike, targets: ArrayLike, up: ArrayLike = (0.0, 0.0, 1.0)) -> FloatArray:
    """(N, 4, 4) ``look_at`` of each of eyes (N, 3) towards targets (N, 3)."""
    eye_v = np.asarray(eyes, dtype=np.float64).reshape(-1, 3)
    forward = np.asarray(targets, dtype=np.float64).reshape(-1, 3) - eye_v
    norm = np.linalg.norm(forward, axis=1)
    if not (norm > 0).all():
        raise ValueError("look_at: eye and target coincide")
    forward /= norm[:, None]
    up_v = np.asarray(up, dtype=np.float64).reshape(3)
    right = np.cross(forward, up_v)
    along_up = np.linalg.norm(right, axis=1) < 1e-6 * np.linalg.norm(up_v)
    right[along_up] = np.cross(forward[along_up], np.roll(up_v, 1) + np.array([0.0, 1e-3, 0.0]))
    right /= np.linalg.norm(right, axis=1)[:, None]
    poses = np.zeros((len(eye_v), 4, 4))
    poses[:, :3, 0], poses[:, :3, 1], poses[:, :3, 2], poses[:, :3, 3] = right, np.cross(forward, right), forward, eye_v
    poses[:, 3, 3] = 1.0
    return poses


def fibonacci_directions(count: int) -> FloatArray:
    """(count, 3) unit vectors spread evenly over the sphere (a Fibonacci lattice)."""
    i = np.arange(count) + 0.5
    z = 1.0 - 2.0 * i / count
    azimuth = math.pi * (3.0 - math.sqrt(5.0)) * i
    r = np.sqrt(1.0 - z * z)
    return np.column_stack([r * np.cos(azimuth), r * np.sin(azimuth), z])


def occupancy_grid(
    snapshot: CloudSnapshot | SurfaceView,
    *,
    seen_empty_keys: SeenKeys,
    seen_voxel_m: float,
    center: ArrayLike | None = None,
    object_radius_m: float | None = None,
) -> OccupancyGrid:
    """The surface seen and the space around it on a grid of ``seen_voxel_m`` voxels: surface voxels (the fused
    cells in them, their positional variance along the mean normal), seen-empty voxels (seen_empty_keys: packed
    keys, or several arrays of them such as ``SeenSpace.slots()``; entries -1 are skipped) and the unobserved rest;
    the object's centre (default: the centre of the surface's bounding box) and radius (default: its farthest
    cell from the centre)."""
    voxel = as_positive_float(seen_voxel_m, name="seen_voxel_m")
    if len(snapshot) == 0:
        raise ValueError("no fused cells yet: a next view needs a first frame")
    positions = np.ascontiguousarray(snapshot.positions, dtype=np.float64)
    low, high = _bounds(positions)
    lo = np.floor(low / voxel).astype(np.int64) - PAD_VOXELS
    hi = np.floor(high / voxel).astype(np.int64) + PAD_VOXELS
    shape = tuple(int(s) for s in hi - lo + 1)
    if math.prod(shape) > MAX_GRID_VOXELS:
        raise ValueError(
            f"the volume of interest is {shape} voxels of {voxel} m, more than {MAX_GRID_VOXELS}: plan with "
            "coarser seen-empty voxels"
        )
    state = np.zeros(math.prod(shape), np.int8)  # flat, C order
    dims = np.array(shape, np.int64)
    for keys in [seen_empty_keys] if isinstance(seen_empty_keys, np.ndarray) else seen_empty_keys:
        _mark_empty(np.ascontiguousarray(keys, dtype=np.int64).reshape(-1), lo, dims, state)
    surface = np.empty(math.prod(shape), np.int32)  # set only where the state is SURFACE (and read only there)
    centre = 0.5 * (low + high) if center is None else np.asarray(center, dtype=np.float64).reshape(3)
    cells, precision, normal, farthest = _surface_voxels(
        positions, np.ascontiguousarray(snapshot.normals), np.ascontiguousarray(snapshot.covariance6), voxel, lo,
        dims, centre, state, surface,
    )  # fmt: skip
    # the harmonic mean: a voxel measured well stays so when noise spills a few fresh cells into it
    variance = np.asarray(cells / precision, dtype=np.float64)
    length = np.linalg.norm(normal, axis=1)
    unit_normal = np.asarray(
        np.where(length[:, None] > 1e-9, normal / np.maximum(length, 1e-12)[:, None], [0.0, 0.0, 1.0]), np.float64
    )
    radius = farthest if object_radius_m is None else object_radius_m
    return OccupancyGrid(
        state.reshape(shape),
        surface.reshape(shape),
        variance,
        unit_normal,
        cells,
        lo.astype(np.float64) * voxel,
        voxel,
        centre,
        max(radius, voxel),
    )


def candidate_poses(
    *, workspace: Workspace, camera: Camera, center: FloatArray, object_radius_m: float, seed: int = 0
) -> FloatArray:
    """(N, 4, 4) candidate camera poses of the workspace, each looking at the object's centre or near it."""
    up = np.asarray(workspace.up, dtype=np.float64)
    up /= np.linalg.norm(up)
    radius = workspace.radius_m
    if radius is None:
        fit = object_radius_m / math.sin(camera.half_fov_rad)
        radius = min(max(fit, camera.min_range_m + object_radius_m), camera.max_range_m)
    if not camera.min_range_m < radius <= camera.max_range_m + object_radius_m:
        raise ValueError(
            f"workspace radius {radius:.3g} m is outside the camera's range "
            f"{camera.min_range_m}..{camera.max_range_m} m"
        )
    if workspace.shape == "ring":
        per_ring = max(1, workspace.positions // len(workspace.ring_elevations_deg))
        side = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
        side /= np.linalg.norm(side)
        third = np.cross(up, side)
        rows = []
        for elevation in np.radians(workspace.ring_elevations_deg):
            azimuth = 2 * math.pi * (np.arange(per_ring) + 0.5) / per_ring
            rows.append(math.cos(elevation) * (np.cos(azimuth)[:, None] * side + np.sin(azimuth)[:, None] * third)
                        + math.sin(elevation) * up)  # fmt: skip
        positions = center + radius * np.vstack(rows)
    elif workspace.shape == "free":
        radii = np.linspace(max(camera.min_range_m + object_radius_m, 0.6 * radius), radius * 1.5, 3)
        directions = fibonacci_directions(workspace.positions)
        positions = np.vstack([center + r * directions for r in radii])
    else:
        directions = fibonacci_directions(workspace.positions * (2 if workspace.shape == "hemisphere" else 1))
        if workspace.shape == "hemisphere":
            directions = directions[directions @ up >= 0.0]
        positions = center + radius * directions
    rng = np.random.default_rng(seed)
    # each position looks at the centre, and at two points a third of the object's radius off it
    offsets = np.vstack([np.zeros(3), rng.normal(size=(2, 3))])
    offsets[1:] *= object_radius_m / 3 / np.linalg.norm(offsets[1:], axis=1, keepdims=True)
    eyes = np.repeat(positions, len(offsets), axis=0)
    return look_at_many(eyes, center + np.tile(offsets, (len(positions), 1)), up)


def next_best_views(
    snapshot: CloudSnapshot | SurfaceView,
    *,
    seen_empty_keys: SeenKeys,
    seen_voxel_m: float,
    camera: Camera,
    observation_variance: ObservationVariance,
    workspace: Workspace | None = None,
    current_pose: ArrayLike | None = None,
    taken_poses: ArrayLike | None = None,
    k: int = 3,
    objective: Literal["information", "unobserved"] = "information",
    travel_per_m: float = 0.25,
    rays: tuple[int, int] = (64, 48),
    candidates: FloatArray | None = None,
    shortlist: int | None = SHORTLIST,
    seed: int = 0,
    grid: OccupancyGrid | None = None,
) -> list[NextView]:
    """The ``k`` best next views, best first (see the module's docstring).

    snapshot: the fused cloud; seen_empty_keys: packed keys of voxels of ``seen_voxel_m`` seen empty
    (``SeenSpace.keys()`` or, without a copy, each layer's ``SeenSpace.slots()``); observation_variance:
    sigma_n^2(range, incidence) of the sensor; current_pose (4, 4): where the camera is (travel is measured from
    it; None: no travel cost); taken_poses (M, 4, 4): views taken already (their frontier gain counts none);
    rays: columns x rows of rays cast per view; candidates: (N, 4, 4) poses to rank
    instead of the workspace's; shortlist: with more candidates than that, each choice first scores every
    candidate left with ``COARSE_RAYS`` times fewer rays each way and casts only that many of the best in full
    (None: every candidate in full, lazily); grid: ``occupancy_grid`` of this snapshot and these seen-empty keys
    with the workspace's centre and object radius, built once for several queries (None: built here). Raises
    ValueError on an empty cloud or a bad argument.
    """
    k = as_positive_int(k, name="k", at_most=64)
    keep = None if shortlist is None else as_positive_int(shortlist, name="shortlist")
    plan = _Plan.build(
        snapshot, seen_empty_keys=seen_empty_keys, seen_voxel_m=seen_voxel_m, camera=camera,
        observation_variance=observation_variance, workspace=workspace, current_pose=current_pose,
        taken_poses=taken_poses, objective=objective, travel_per_m=travel_per_m, rays=rays, candidates=candidates,
        seed=seed, grid=grid,
    )  # fmt: skip
    if keep is not None and len(plan.poses) > keep:
        return _shortlisted_views(plan, k=k, keep=keep)
    chosen: list[NextView] = []
    first = plan.score(np.arange(len(plan.poses)))
    heap = [(-plan.value(i, first[i]), i, 0) for i in range(len(plan.poses))]
    heapq.heapify(heap)
    while heap and len(chosen) < k:
        _, index, fresh_at = heapq.heappop(heap)
        if fresh_at != len(chosen):  # scored before the last choice: rescore, and take it if it stays on top
            heapq.heappush(heap, (-plan.value(index, plan.cast(index, commit=False)), index, len(chosen)))
            continue
        chosen.append(plan.view(index, plan.cast(index, commit=True)))
    return chosen


def _shortlisted_views(plan: _Plan, *, k: int, keep: int) -> list[NextView]:
    """Greedy choice of ``k`` views, each among the ``keep`` best rough scores (and the views ``must`` below).

    The frontier and uncertainty sums of a few rays estimate the same areas as those of many: the best in full
    are almost always among the best of the rough scores, made afresh after each choice. When one is not, a later
    choice can gain more than an earlier one did; as a gain only shrinks as views are chosen, that view would have
    gained more still at the earlier choice. It is then scored in full at every choice, and the choice starts
    again, so that the views come best first.
    """
    must: set[int] = set()
    while True:
        left = np.ones(len(plan.poses), np.bool_)
        chosen: list[NextView] = []
        while len(chosen) < min(k, len(plan.poses)):
            open_ = np.flatnonzero(left)
            rough = plan.values(open_, plan.score(open_, coarse=True))
            top = open_[np.argsort(-rough, kind="stable")[:keep]]
            top = np.concatenate([top, [i for i in sorted(must) if left[i] and i not in top]]).astype(np.int64)
            index = int(top[int(np.argmax(plan.values(top, plan.score(top))))])
            left[index] = False
            chosen.append(plan.view(index, plan.cast(index, commit=True)))
            if len(chosen) > 1 and chosen[-1].gain > chosen[-2].gain and index not in must:
                must.add(index)
                plan.reset()
                break
        else:
            return chosen


def best_view_of_each(
    snapshot: CloudSnapshot | SurfaceView,
    *,
    seen_empty_keys: SeenKeys,
    seen_voxel_m: float,
    camera: Camera,
    observation_variance: ObservationVariance,
    candidates: FloatArray,
    groups: ArrayLike,
    current_pose: ArrayLike | None = None,
    travel_per_m: float = 0.25,
    rays: tuple[int, int] = (64, 48),
    grid: OccupancyGrid | None = None,
) -> dict[int, NextView]:
    """The best of the candidate views (N, 4, 4) of each group (groups (N,) ints, e.g. the views aimed at one
    region), each scored alone as ``next_best_views`` scores them; groups whose views all stand inside the
    surface have none. grid: as ``next_best_views``'s (built without a centre or object radius)."""
    labels = np.asarray(groups, dtype=np.int64).reshape(-1)
    poses = np.asarray(candidates, dtype=np.float64).reshape(-1, 4, 4)
    if len(labels) != len(poses):
        raise ValueError(f"groups has {len(labels)} labels for {len(poses)} candidates")
    plan = _Plan.build(
        snapshot, seen_empty_keys=seen_empty_keys, seen_voxel_m=seen_voxel_m, camera=camera,
        observation_variance=observation_variance, workspace=None, current_pose=current_pose, taken_poses=None,
        objective="information", travel_per_m=travel_per_m, rays=rays, candidates=poses, seed=0, grid=grid,
    )  # fmt: skip
    first = plan.score(np.arange(len(plan.poses)))
    best: dict[int, tuple[float, int]] = {}
    for i, label in enumerate(labels[plan.kept]):
        gain = plan.value(i, first[i])
        if int(label) not in best or gain > best[int(label)][0]:
            best[int(label)] = (gain, i)
    return {label: plan.view(i, first[i]) for label, (_, i) in best.items()}


@dataclass(eq=False)
class _Plan:
    """The grid and candidates of one planning query; the grid's state and variances change as views are taken."""

    poses: FloatArray  # (N, 4, 4) the candidates that do not stand inside the surface
    kept: NDArray[np.bool_]  # which of the candidates given (or generated) those are
    grid: OccupancyGrid
    arguments: tuple[Any, ...]  # the grid and camera arguments of _cast, after the pose
    coarse_rays: tuple[FloatArray, FloatArray]  # directions and footprints of COARSE_RAYS fewer rays each way
    taken: NDArray[np.bool_]  # (N,) the candidates near a view taken: no frontier gain
    here: FloatArray | None
    objective: str
    travel_per_m: float

    @classmethod
    def build(
        cls,
        snapshot: CloudSnapshot | SurfaceView,
        *,
        seen_empty_keys: SeenKeys,
        seen_voxel_m: float,
        camera: Camera,
        observation_variance: ObservationVariance,
        workspace: Workspace | None,
        current_pose: ArrayLike | None,
        taken_poses: ArrayLike | None,
        objective: str,
        travel_per_m: float,
        rays: tuple[int, int],
        candidates: FloatArray | None,
        seed: int,
        grid: OccupancyGrid | None,
    ) -> _Plan:
        if objective not in OBJECTIVES:
            raise ValueError(f"unknown objective {objective!r}; known: {', '.join(OBJECTIVES)}")
        if not (math.isfinite(travel_per_m) and travel_per_m >= 0):
            raise ValueError(f"travel_per_m must be finite and >= 0, got {travel_per_m}")
        workspace = Workspace() if workspace is None else workspace
        if grid is None:
            grid = occupancy_grid(snapshot, seen_empty_keys=seen_empty_keys, seen_voxel_m=seen_voxel_m,
                                  center=workspace.center, object_radius_m=workspace.object_radius_m)  # fmt: skip
        elif not isinstance(grid, OccupancyGrid):
            raise ValueError(f"grid must be an OccupancyGrid (fusion.next_views.occupancy_grid), got {type(grid)}")
        if candidates is None:
            poses = candidate_poses(workspace=workspace, camera=camera, center=grid.center,
                                    object_radius_m=grid.radius, seed=seed)  # fmt: skip
        else:
            poses = np.asarray(candidates, dtype=np.float64).reshape(-1, 4, 4)
        kept = ~_inside_surface(grid, poses[:, :3, 3])  # a camera cannot stand inside what it scans
        if not kept.any():
            raise ValueError("no candidate views in the workspace (all inside the surface seen)")
        columns, rows = (as_positive_int(r, name="rays", at_most=1024) for r in rays)
        directions, footprint = _camera_rays(camera, columns, rows)
        table = _variance_table(camera, observation_variance)
        here = None if current_pose is None else np.asarray(current_pose, dtype=np.float64).reshape(4, 4)[:3, 3]
        fine = snapshot.voxel_size
        arguments = (
            directions, footprint, grid.state.copy(), grid.surface, grid.variance.copy(), grid.normal, grid.cells,
            grid.origin, grid.voxel, (grid.center - grid.origin) / grid.voxel, (grid.radius / grid.voxel + 0.5) ** 2,
            fine, fine * fine / 12.0, float(camera.K[0, 0]), camera.min_range_m, camera.max_range_m,
            math.cos(math.radians(camera.max_incidence_deg)), table,
        )  # fmt: skip
        coarse = _camera_rays(camera, max(1, columns // COARSE_RAYS), max(1, rows // COARSE_RAYS))
        taken = _near_taken(poses[kept], taken_poses)
        return cls(poses[kept], kept, grid, arguments, coarse, taken, here, objective, travel_per_m)

    def reset(self) -> None:
        """Undo the views taken (``cast(commit=True)``): the grid's state and variances as built."""
        self.arguments[2][...] = self.grid.state
        self.arguments[4][...] = self.grid.variance

    def score(self, indices: NDArray[np.int64], *, coarse: bool = False) -> FloatArray:
        """(n, 4) ``_cast`` parts of the candidates ``indices`` on the grid as it stands, in parallel."""
        arguments = (*self.coarse_rays, *self.arguments[2:]) if coarse else self.arguments
        kernel: Any = _cast_all  # mypy cannot count a starred tuple's arguments
        return np.asarray(kernel(np.ascontiguousarray(self.poses[indices]), *arguments))

    def values(self, indices: NDArray[np.int64], parts: FloatArray) -> FloatArray:
        return np.array([self.value(int(i), p) for i, p in zip(indices, parts, strict=True)])

    def travel(self, index: int) -> float:
        return 0.0 if self.here is None else float(np.linalg.norm(self.poses[index][:3, 3] - self.here))

    def value(self, index: int, parts: FloatArray) -> float:
        parts = self._counted(index, parts)
        gain = parts[0] + parts[1] if self.objective == "information" else parts[2]
        return float(gain * math.exp(-self.travel_per_m * self.travel(index)))

    def cast(self, index: int, *, commit: bool) -> FloatArray:
        """Score candidate ``index`` on the grid as it stands (with ``commit``: then take it)."""
        kernel: Any = _cast  # mypy cannot count a starred tuple's arguments
        return np.asarray(kernel(self.poses[index], *self.arguments, commit))

    def _counted(self, index: int, parts: FloatArray) -> FloatArray:
        """The parts of a _cast that count: none of the frontier or unobserved voxels of a view taken."""
        if not self.taken[index]:
            return parts
        return np.array([parts[0], 0.0, 0.0, parts[3]])

    def view(self, index: int, parts: FloatArray) -> NextView:
        parts = self._counted(index, parts)
        pose = self.poses[index].copy()
        travel = self.travel(index)
        return NextView(
            pose=pose,
            position=pose[:3, 3].copy(),
            target=_target_of(pose, self.grid.center),
            gain=self.value(index, parts),
            components={
                "uncertainty": float(parts[0]),
                "frontier": float(parts[1]),
                "unobserved": float(parts[2]),
                "travel_m": travel,
                "travel_factor": math.exp(-self.travel_per_m * travel),
            },
            visible_cells=int(parts[3]),
        )


def _near_taken(poses: FloatArray, taken_poses: ArrayLike | None) -> NDArray[np.bool_]:
    """(N,) whether each of poses (N, 4, 4) lies within TAKEN_DISTANCE_M of one of taken_poses (M, 4, 4) and
    looks within TAKEN_ANGLE_DEG of its direction."""
    near = np.zeros(len(poses), np.bool_)
    if taken_poses is None:
        return near
    taken = np.asarray(taken_poses, dtype=np.float64).reshape(-1, 4, 4)
    if not np.isfinite(taken).all():
        raise ValueError("taken_poses must be finite (M, 4, 4) camera-to-world poses")
    cosine = math.cos(math.radians(TAKEN_ANGLE_DEG))
    for start in range(0, len(taken), 1024):  # (N, 1024) at a time
        block = taken[start : start + 1024]
        apart = np.linalg.norm(poses[:, None, :3, 3] - block[None, :, :3, 3], axis=2)
        turned = np.einsum("nk,mk->nm", poses[:, :3, 2], block[:, :3, 2])
        near |= ((apart <= TAKEN_DISTANCE_M) & (turned >= cosine)).any(axis=1)
    return near


def _inside_surface(grid: OccupancyGrid, positions: FloatArray) -> NDArray[np.bool_]:
    """(N,) whether each position (N, 3) lies in a surface voxel of the grid."""
    index = np.floor((positions - grid.origin) / grid.voxel).astype(np.int64)
    inside = np.all((index >= 0) & (index < np.array(grid.state.shape)), axis=1)
    out = np.zeros(len(positions), np.bool_)
    out[inside] = grid.state[tuple(index[inside].T)] == SURFACE
    return out


def _target_of(pose: FloatArray, center: FloatArray) -> FloatArray:
    """The point on the view's axis nearest the object's centre."""
    forward = pose[:3, 2]
    return np.asarray(pose[:3, 3] + max(float((center - pose[:3, 3]) @ forward), 0.0) * forward)


def _camera_rays(camera: Camera, columns: int, rows: int) -> tuple[FloatArray, FloatArray]:
    """(R, 3) unit ray directions in the camera frame through a columns x rows grid of pixel blocks, and (R,)
    each block's area per squared range (steradian-like: a ray at range r covers footprint * r^2 square metres
    of a surface facing it)."""
    K = np.asarray(camera.K, dtype=np.float64)
    u = (np.arange(columns) + 0.5) * camera.width / columns
    v = (np.arange(rows) + 0.5) * camera.height / rows
    uu, vv = np.meshgrid(u, v)
    x, y = (uu.ravel() - K[0, 2]) / K[0, 0], (vv.ravel() - K[1, 2]) / K[1, 1]
    rays = np.column_stack([x, y, np.ones_like(x)])
    length = np.linalg.norm(rays, axis=1)
    block = (camera.width / columns / K[0, 0]) * (camera.height / rows / K[1, 1])  # on the z = 1 plane
    return rays / length[:, None], block / length**3  # the z = 1 patch seen from the ray's range


def _variance_table(camera: Camera, observation_variance: ObservationVariance) -> FloatArray:
    """sigma_n^2 on a (range, incidence) grid: ``_RANGE_BINS`` ranges over the camera's range, ``_ANGLE_BINS``
    incidences up to its limit."""
    ranges = np.linspace(max(camera.min_range_m, 1e-3), camera.max_range_m, _RANGE_BINS)
    angles = np.linspace(0.0, math.radians(camera.max_incidence_deg), _ANGLE_BINS)
    rr, aa = np.meshgrid(ranges, angles, indexing="ij")
    table = np.asarray(observation_variance(rr.ravel(), aa.ravel()), dtype=np.float64).reshape(rr.shape)
    if not (np.isfinite(table).all() and (table > 0).all()):
        raise ValueError("observation_variance must be finite and > 0 over the camera's range")
    return np.ascontiguousarray(table)


@njit(cache=True, nogil=True)
def _bounds(positions: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The lowest and highest coordinates (3,), (3,) of positions (N, 3), N > 0."""
    low, high = positions[0].copy(), positions[0].copy()
    for i in range(1, positions.shape[0]):
        for a in range(3):
            low[a] = min(low[a], positions[i, a])
            high[a] = max(high[a], positions[i, a])
    return low, high


@njit(cache=True, nogil=True)
def _surface_voxels(
    positions: NDArray[np.float64],
    normals: NDArray[np.floating[Any]],
    covariance6: NDArray[np.floating[Any]],
    voxel: float,
    lo: NDArray[np.int64],
    shape: NDArray[np.int64],
    centre: NDArray[np.float64],
    state: NDArray[np.int8],
    surface: NDArray[np.int32],
) -> tuple[NDArray[np.int32], FloatArray, FloatArray, float]:
    """Mark the voxels of the cells (positions (N, 3) inside the flat grid ``state`` of ``shape`` from ``lo``) as
    SURFACE, numbering them in ``surface``; per surface voxel (S,): its cells, the sum of their precisions
    1 / (n^T Sigma n) along their normals, and the sum of the normals (S, 3); and the farthest cell's distance from
    ``centre``."""
    n = positions.shape[0]
    cells = np.zeros(n, np.int32)
    precision = np.zeros(n)
    normal = np.zeros((n, 3))
    count, farthest = 0, 0.0
    for i in range(n):
        x = np.int64(math.floor(positions[i, 0] / voxel)) - lo[0]
        y = np.int64(math.floor(positions[i, 1] / voxel)) - lo[1]
        z = np.int64(math.floor(positions[i, 2] / voxel)) - lo[2]
        flat = (x * shape[1] + y) * shape[2] + z
        if state[flat] == SURFACE:
            j = surface[flat]
        else:
            j = count
            surface[flat] = j
            state[flat] = SURFACE
            count += 1
        a, b, c = np.float64(normals[i, 0]), np.float64(normals[i, 1]), np.float64(normals[i, 2])
        c0, c1, c2 = np.float64(covariance6[i, 0]), np.float64(covariance6[i, 1]), np.float64(covariance6[i, 2])
        c3, c4, c5 = np.float64(covariance6[i, 3]), np.float64(covariance6[i, 4]), np.float64(covariance6[i, 5])
        along = c0 * a * a + c3 * b * b + c5 * c * c + 2.0 * (c1 * a * b + c2 * a * c + c4 * b * c)
        cells[j] += 1
        precision[j] += 1.0 / max(along, 1e-12)
        normal[j, 0] += a
        normal[j, 1] += b
        normal[j, 2] += c
        dx, dy, dz = positions[i, 0] - centre[0], positions[i, 1] - centre[1], positions[i, 2] - centre[2]
        farthest = max(farthest, dx * dx + dy * dy + dz * dz)
    return cells[:count].copy(), precision[:count].copy(), normal[:count].copy(), math.sqrt(farthest)


@njit(cache=True, nogil=True, parallel=True)
def _mark_empty(
    keys: NDArray[np.int64], lo: NDArray[np.int64], shape: NDArray[np.int64], state: NDArray[np.int8]
) -> None:
    """Set the flat (C-order) grid ``state`` of ``shape`` whose voxel (0, 0, 0) is ``lo`` to EMPTY at each packed
    voxel key inside it (keys -1, a hash table's empty slots, are skipped)."""
    mask, offset = np.int64(_KEY_MASK), np.int64(_KEY_OFFSET)
    for i in prange(keys.shape[0]):  # threads may write the same voxel: the same value
        key = keys[i]
        if key < 0:
            continue
        x = ((key >> 42) & mask) - offset - lo[0]
        y = ((key >> 21) & mask) - offset - lo[1]
        z = (key & mask) - offset - lo[2]
        if 0 <= x < shape[0] and 0 <= y < shape[1] and 0 <= z < shape[2]:
            state[(x * shape[1] + y) * shape[2] + z] = EMPTY


@njit(cache=True, nogil=True, parallel=True)
def _cast_all(
    poses: NDArray[np.float64],
    directions: NDArray[np.float64],
    footprint: NDArray[np.float64],
    state: NDArray[np.int8],
    surface: NDArray[np.int32],
    variance: NDArray[np.float64],
    normal: NDArray[np.float64],
    cells: NDArray[np.int32],
    origin: NDArray[np.float64],
    voxel: float,
    interest: NDArray[np.float64],
    interest_r2: float,
    fine: float,
    resolution2: float,
    focal: float,
    min_range: float,
    max_range: float,
    cos_limit: float,
    table: NDArray[np.float64],
) -> NDArray[np.float64]:
    """(N, 4) ``_cast`` of each of the poses (N, 4, 4), without committing any."""
    out = np.empty((poses.shape[0], 4))
    for i in prange(poses.shape[0]):
        out[i] = _cast(poses[i], directions, footprint, state, surface, variance, normal, cells, origin, voxel,
                       interest, interest_r2, fine, resolution2, focal, min_range, max_range, cos_limit, table,
                       False)  # fmt: skip
    return out


@njit(cache=True, nogil=True)
def _cast(
    pose: NDArray[np.float64],
    directions: NDArray[np.float64],
    footprint: NDArray[np.float64],
    state: NDArray[np.int8],
    surface: NDArray[np.int32],
    variance: NDArray[np.float64],
    normal: NDArray[np.float64],
    cells: NDArray[np.int32],
    origin: NDArray[np.float64],
    voxel: float,
    interest: NDArray[np.float64],
    interest_r2: float,
    fine: float,
    resolution2: float,
    focal: float,
    min_range: float,
    max_range: float,
    cos_limit: float,
    table: NDArray[np.float64],
    commit: bool,
) -> NDArray[np.float64]:
    """[uncertainty gain (cells), frontier gain (cells), unobserved voxels seen, visible cells] of one view,
    counting only voxels within sqrt(interest_r2) of ``interest`` (grid units); with ``commit`` the view counts as
    taken: what it reveals is REVEALED and the variance of what it sees drops."""
    out = np.zeros(4)
    nx, ny, nz = state.shape[0], state.shape[1], state.shape[2]
    # the camera in grid units
    ex, ey, ez = (pose[0, 3] - origin[0]) / voxel, (pose[1, 3] - origin[1]) / voxel, (pose[2, 3] - origin[2]) / voxel
    n_range, n_angle = table.shape[0], table.shape[1]
    range_step = (max_range - max(min_range, 1e-3)) / (n_range - 1)
    angle_step = math.acos(cos_limit) / (n_angle - 1)
    hits = np.empty(directions.shape[0], np.int32)  # the surface voxel each ray sees (at most one)
    n_hits = 0
    revealed = np.empty((directions.shape[0], 3), np.int64)  # marked once the view is done: its rays meet them
    n_revealed = 0
    max_t = max_range / voxel
    for r in range(directions.shape[0]):
        cx, cy, cz = directions[r, 0], directions[r, 1], directions[r, 2]
        dx = pose[0, 0] * cx + pose[0, 1] * cy + pose[0, 2] * cz
        dy = pose[1, 0] * cx + pose[1, 1] * cy + pose[1, 2] * cz
        dz = pose[2, 0] * cx + pose[2, 1] * cy + pose[2, 2] * cz
        # the ray's entry into and exit from the grid's box (slabs), in voxels along the unit ray
        t0, t1 = 0.0, max_t
        for o, d, n in ((ex, dx, nx), (ey, dy, ny), (ez, dz, nz)):
            if abs(d) < 1e-12:
                if o < 0.0 or o >= n:
                    t1 = -1.0
            else:
                a, b = (0.0 - o) / d, (n - o) / d
                if a > b:
                    a, b = b, a
                t0, t1 = max(t0, a), min(t1, b)
        if t0 >= t1:
            continue
        t0 += 1e-9
        px, py, pz = ex + t0 * dx, ey + t0 * dy, ez + t0 * dz
        ix = min(max(math.floor(px), 0), nx - 1)
        iy = min(max(math.floor(py), 0), ny - 1)
        iz = min(max(math.floor(pz), 0), nz - 1)
        sx, sy, sz = 1 if dx > 0 else -1, 1 if dy > 0 else -1, 1 if dz > 0 else -1
        tx = t0 + ((ix + (sx > 0)) - px) / dx if dx != 0 else np.inf
        ty = t0 + ((iy + (sy > 0)) - py) / dy if dy != 0 else np.inf
        tz = t0 + ((iz + (sz > 0)) - pz) / dz if dz != 0 else np.inf
        ddx = abs(1.0 / dx) if dx != 0 else np.inf
        ddy = abs(1.0 / dy) if dy != 0 else np.inf
        ddz = abs(1.0 / dz) if dz != 0 else np.inf
        visibility = 1.0
        frontier_done = False
        t = t0
        while t < t1:
            s = state[ix, iy, iz]
            distance = t * voxel  # metres from the camera to where the ray enters this voxel
            gx, gy, gz = ix + 0.5 - interest[0], iy + 0.5 - interest[1], iz + 0.5 - interest[2]
            counts = gx * gx + gy * gy + gz * gz <= interest_r2  # within the object's reach
            if s == SURFACE:
                j = surface[ix, iy, iz]
                cosine = abs(dx * normal[j, 0] + dy * normal[j, 1] + dz * normal[j, 2])
                if counts and distance >= min_range and cosine >= cos_limit:
                    rb = min(max(int((distance - min_range) / range_step + 0.5), 0), n_range - 1)
                    ab = min(int(math.acos(min(cosine, 1.0)) / angle_step + 0.5), n_angle - 1)
                    samples = (fine * focal / distance) ** 2 * cosine  # pixels per cell
                    q = visibility * samples * variance[j] / table[rb, ab]
                    patch = footprint[r] * distance * distance / cosine / (fine * fine)  # cells the ray covers
                    before = max(0.0, 1.0 - resolution2 / variance[j])
                    after = max(0.0, 1.0 - resolution2 * (1.0 + q) / variance[j])
                    out[0] += visibility * patch * (before - after)
                    if visibility >= 0.5:
                        hits[n_hits] = j
                        n_hits += 1
                    if commit:
                        variance[j] /= 1.0 + q
                break
            if s == REVEALED:  # what a chosen view will see there, surface or not, is taken: no gain beyond it
                break
            if s == UNKNOWN:
                if counts and distance >= min_range:
                    out[2] += visibility
                    if not frontier_done:
                        out[1] += visibility * footprint[r] * distance * distance / (fine * fine)
                        frontier_done = True
                        if commit:
                            revealed[n_revealed, 0], revealed[n_revealed, 1], revealed[n_revealed, 2] = ix, iy, iz
                            n_revealed += 1
                visibility *= UNOBSERVED_VISIBILITY
                if visibility < 1e-3:
                    break
            if tx <= ty and tx <= tz:
                t = tx
                ix += sx
                tx += ddx
                if ix < 0 or ix >= nx:
                    break
            elif ty <= tz:
                t = ty
                iy += sy
                ty += ddy
                if iy < 0 or iy >= ny:
                    break
            else:
                t = tz
                iz += sz
                tz += ddz
                if iz < 0 or iz >= nz:
                    break
    if n_hits > 0:
        for j in np.unique(hits[:n_hits]):
            out[3] += cells[j]
    for i in range(n_revealed):
        state[revealed[i, 0], revealed[i, 1], revealed[i, 2]] = REVEALED
    return out
