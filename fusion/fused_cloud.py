"""The incremental, confidence-weighted fused cloud: the one mutable object of the numerical core.

A sparse voxel hash whose cells keep weighted sufficient statistics of the observations that fell in
them (count, W = sum w, sum w^2, sum w (p - c) about the cell centre c, the scatter sum w (p - mu)(p - mu)^T
about their mean mu, sum w Omega). Each cell is one fused point: the fidelity-weighted mean mu, with the
covariance of that mean. Integrating a frame costs time proportional to the frame: its points are added to
their cells, and the cells it touched are queued with their sums as they were.

One kernel, phi(d) = exp(-d^2 / sigma^2) of Eq. 11 with sigma = ``kernel_sigma_m`` in metres, stated by every
snapshot and used by ``fusion.cloud_maps`` and the regions too. A cell i keeps kernel sums about its centre
x_i over every cell c whose mean lies within ``cutoff`` sigma of x_i: phi(|mu_c - x_i|) times c's weight, first
and second moments (and noise, Eq. 8). They are linear in the cells' moments, so a refresh (``refresh()``,
which ``snapshot()`` calls unless told not to) adds each queued cell's terms now minus its terms then to the
sums of the cells around it, and sums new cells afresh; C_i about the cell's mean, normals and lambda_i
(Sec. 3.2) follow exactly from the sums (``_cells.refresh_cells``). The cost of a refresh is that of the cells
touched since the last one times the cells within the kernel's reach of them.

C_i is Eq. 3 at mu_i over the raw observations within the cutoff, exactly, except for two approximations:
phi is taken at each cell's mean rather than at each observation, and centred at the cell's centre x_i rather
than at its mean (|mu_i - x_i| <= sqrt(3) h / 2 for cells of edge h; the scatter itself is about mu_i). For an
observation p at offset r from its cell's mean (|r| <= sqrt(3) h) at distance d from the kernel's centre,
phi(|p - x|) / phi(d) lies within exp(+-(2 d |r| + |r|^2) / sigma^2); both errors shrink as the cells get small
against sigma, vanish for observations at the cells' centres, and are measured against the literal Eq. 3 / 8
in tests/fusion/test_cell_statistics.py (median |lambda error| <= 0.05 on noisy planes at 5, 10 and 20 mm
cells and on two real 7-Scenes Kinect frames; no real OAK depth frame was available).

Fidelity weights (Sec. 6.2): an observation's weight is its confidence (when the caller has one, e.g.
1 - d lambda from its own scan) times its inverse noise variance relative to 1 mm^2,
w = c * (1e-6 m^2) / (tr Omega / 3), so a noisy observation cannot drag a well-observed surface.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusion import _cells
from fusion._validation import as_positive_float
from fusion.cell_tables import CellTable
from fusion.local_fits import DEFAULT_CUTOFF
from fusion.poses import check_rigid, pose_point_covariances

FloatArray = NDArray[np.float64]
REFERENCE_VARIANCE = 1e-6  # (1 mm)^2: an observation with 1 mm sigma on each axis has fidelity 1
DEFAULT_KERNEL_VOXELS = 1.5  # the default kernel sigma, in cells (measured: docs/BENCHMARKS.md, issue 16)
MAX_REACH = 8
_SYM_I = np.array(_cells.SYM_I)
_SYM_J = np.array(_cells.SYM_J)


def _outer6(s1c: FloatArray, w: FloatArray) -> FloatArray:
    """(N, 6) W v v^T with v = s1c / W (xx xy xz yy yz zz): the scatter about a cell's centre minus the one about
    its mean (W = 0 rows give 0)."""
    v = s1c / np.where(w > 0, w, 1.0)[:, None]
    return np.asarray((w[:, None] * v[:, _SYM_I] * v[:, _SYM_J]), dtype=np.float64)


def sym6_to_matrices(sym6: NDArray[Any]) -> FloatArray:
    """(N, 6) xx xy xz yy yz zz -> (N, 3, 3) float64."""
    out = np.empty((len(sym6), 3, 3))
    out[:, _SYM_I, _SYM_J] = sym6
    out[:, _SYM_J, _SYM_I] = sym6
    return out


@dataclass(frozen=True)
class IntegrationReport:
    """What one ``integrate`` call did."""

    frame: int
    points: int
    new_cells: int
    touched_cells: int
    pending_cells: int
    cells: int
    seconds: float
    sensor: str | None


@dataclass(frozen=True, eq=False)
class CloudSnapshot:
    """An immutable copy of the fused cloud, safe to read from any thread (arrays of N cells).

    positions (N, 3): fidelity-weighted mean of each cell's observations. normals (N, 3): unit normal of
    lambda_min of C_i, facing the sensors. local_covariance6 (N, 6): C_i or C-bar_i (Eqs. 3, 8), unique
    entries xx xy xz yy yz zz. covariance6 (N, 6): noise covariance of the fused position,
    (sum w Omega / W) * (sum w^2 / W^2) (exact for equal Omega). fidelity (N,): W. variation (N,): lambda_i.
    confidence (N,): 1 - 3 lambda_i (higher = surer; the opposite polarity of the paper's map C_P, whose
    higher values mean less confidence). count (N,): observations. last_frame (N,): frame index last seen.
    kernel_sigma_m: sigma of the kernel phi (Eq. 11) of C_i, metres; cutoff: its truncation, in sigmas.
    stale_frames: frames fused after the statistics were last refreshed (0 for a refreshed snapshot).
    """

    positions: FloatArray
    normals: NDArray[np.float32]
    local_covariance6: NDArray[np.float32]
    covariance6: NDArray[np.float32]
    fidelity: FloatArray
    variation: NDArray[np.float32]
    count: NDArray[np.int32]
    last_frame: NDArray[np.int32]
    keys: NDArray[np.int64]
    voxel_size: float
    kernel_sigma_m: float
    cutoff: float
    frames: int
    stale_frames: int = 0

    def __len__(self) -> int:
        return len(self.positions)

    @property
    def scale(self) -> float:
        """The kernel's sigma in units of the cell size."""
        return self.kernel_sigma_m / self.voxel_size

    @property
    def confidence(self) -> NDArray[np.float32]:
        return np.asarray(1.0 - 3.0 * self.variation, dtype=np.float32)

    @property
    def covariances(self) -> FloatArray:
        """(N, 3, 3) noise covariances of the fused positions."""
        return sym6_to_matrices(self.covariance6)

    @property
    def voxels(self) -> NDArray[np.int64]:
        """(N, 3) integer voxel coordinates of the cells."""
        return np.asarray(_cells.unpack(self.keys))


@dataclass(frozen=True, eq=False)
class SurfaceView:
    """The part of a ``CloudSnapshot`` a view planner reads (the same fields, the same meaning): positions (N, 3),
    normals (N, 3), covariance6 (N, 6) and voxel_size; ``FusedCloud.surface`` copies only these."""

    positions: FloatArray
    normals: NDArray[np.float32]
    covariance6: NDArray[np.float32]
    voxel_size: float

    def __len__(self) -> int:
        return len(self.positions)


@dataclass(frozen=True)
class ConfidenceEstimate:
    """The cells' mean confidence (1 - 3 lambda_i) and the share of cells at or above a threshold, estimated from a
    random sample of the cloud's 4x4x4 blocks with every cell's statistics computed from its moments as they are
    (``FusedCloud.estimate_confidence``), so as of ``frames`` frames fused, whatever the last refresh. The standard
    errors are those of the ratio estimator of cluster sampling (a block's cells are one cluster, without
    replacement): 0 when every block was sampled, the values then being the exact ones."""

    mean_confidence: float
    mean_confidence_se: float
    coverage: float
    coverage_se: float
    sampled_cells: int
    cells: int
    frames: int


T = TypeVar("T", bound=np.generic)


@dataclass(eq=False)
class _RefreshJob:
    """One refresh's work: the kernel's inputs and outputs (copies, or the cloud's own arrays in place)."""

    n: int
    frames: int
    new_from: int
    rebuild: bool
    pending: NDArray[np.int32]
    old: NDArray[np.float32]
    deferred_row: NDArray[np.int32]
    deferred_old: NDArray[np.float32]
    table_keys: NDArray[np.int64]
    table_blocks: NDArray[np.int32]
    block_keys: NDArray[np.int64]
    block_cells: NDArray[np.int32]
    keys: NDArray[np.int64]
    w: FloatArray
    s1: FloatArray
    m2: NDArray[np.float32]
    omega: NDArray[np.float32]
    sums: NDArray[np.float32]
    normals: NDArray[np.float32]
    variation: NDArray[np.float32]
    copied: bool
    voxel_size: float
    kernel_sigma_m: float
    cutoff: float
    noise_aware: bool

    def run(self) -> int:
        """The refresh kernel (``_cells.refresh_cells``, compiled, without the GIL); how many cells it recomputed.
        A copied job first copies the statistics it rewrites (its views of the cloud's until then)."""
        if self.copied:
            self.sums, self.normals, self.variation = self.sums.copy(), self.normals.copy(), self.variation.copy()
        done = _cells.refresh_cells(
            self.new_from, self.rebuild, self.pending, self.old, self.deferred_row, self.deferred_old,
            self.table_keys, self.table_blocks, self.block_keys, self.block_cells, len(self.block_keys),
            self.keys, self.w, self.s1, self.m2, self.omega, self.voxel_size, self.kernel_sigma_m, self.cutoff,
            self.noise_aware, self.sums, self.normals, self.variation,
        )  # fmt: skip
        return int(done)


class FusedCloud:
    """Incremental confidence-weighted merged cloud on a sparse voxel hash.

    voxel_size: cell edge in metres. kernel_sigma_m: sigma of the kernel phi of C_i (Eq. 11), metres (default
    ``DEFAULT_KERNEL_VOXELS`` cells); cutoff: phi is truncated at cutoff * sigma (the batch core's 3), which sets
    how many rings of cells a refresh visits (``statistics_reach``, at most ``MAX_REACH``). noise_aware: use
    C-bar_i (Eq. 8) instead of C_i. fidelity: weight observations (Sec. 6.2); False gives every observation
    weight 1.
    """

    def __init__(
        self,
        voxel_size: float,
        *,
        kernel_sigma_m: float | None = None,
        cutoff: float = DEFAULT_CUTOFF,
        noise_aware: bool = True,
        fidelity: bool = True,
        initial_cells: int = 1 << 16,
    ) -> None:
        self.voxel_size = as_positive_float(voxel_size, name="voxel_size")
        sigma = DEFAULT_KERNEL_VOXELS * self.voxel_size if kernel_sigma_m is None else kernel_sigma_m
        self.kernel_sigma_m = as_positive_float(sigma, name="kernel_sigma_m")
        self.cutoff = as_positive_float(cutoff, name="cutoff")
        self.reach = statistics_reach(self.kernel_sigma_m, voxel_size=self.voxel_size, cutoff=self.cutoff)
        self.noise_aware = bool(noise_aware)
        self.fidelity = bool(fidelity)
        self._lock = threading.Lock()
        self._refresh_lock = threading.Lock()  # one refresh at a time; taken before _lock
        self._n = 0
        self._n_blocks = 0
        self._frames = 0
        self._epoch_frame = 0  # the frames from this one on are not refreshed yet
        self._refreshes = 0  # refreshes finished
        self._refresh_buffers: dict[str, NDArray[Any]] = {}  # what refreshes copy the moments into (keep_buffers)
        self._n_pending = 0
        self._pending = np.zeros(1 << 12, np.int32)
        self._old = np.zeros((1 << 12, 16), np.float32)
        self._new_from = 0  # cells from this slot on were created since the last refresh
        self._rebuild = False  # the next refresh sums every cell afresh (too many pending to keep their old sums)
        self._mean_confidence: float | None = None
        self._allocate(max(int(initial_cells), 16))

    def _allocate(self, capacity: int) -> None:
        self._keys = np.zeros(capacity, np.int64)
        self._count = np.zeros(capacity, np.int32)
        self._last_frame = np.full(capacity, -1, np.int32)
        self._w = np.zeros(capacity)
        self._w2 = np.zeros(capacity, np.float32)
        self._s1 = np.zeros((capacity, 3))  # sum w (p - centre)
        self._m2 = np.zeros((capacity, 6), np.float32)  # sum w (p - mean)(p - mean)^T
        self._omega = np.zeros((capacity, 6), np.float32)
        self._sums = np.zeros((capacity, _cells.SUMS), np.float32)
        self._normals = np.zeros((capacity, 3), np.float32)
        self._variation = np.full(capacity, 1.0 / 3.0, np.float32)
        self._queued = np.zeros(capacity, np.int8)  # 1: in the pending list (since it was touched)
        blocks = max(capacity // 8, 16)
        self._block_keys = np.zeros(blocks, np.int64)
        self._block_cells = np.full((blocks, 64), -1, np.int32)
        self._table_keys, self._table_blocks = _cells.rebuild_table(self._block_keys, 0, _table_size(blocks))

    def _grow_cells(self) -> None:
        capacity = int(len(self._keys) * 1.25) + 1024
        for name in _CELL_ARRAYS:
            old = getattr(self, name)
            new = np.full((capacity, *old.shape[1:]), _FILL.get(name, 0), old.dtype)
            new[: self._n] = old[: self._n]
            setattr(self, name, new)

    def _grow_pending(self) -> None:
        if self._n_pending >= self._pending_limit():
            self._rebuild = True
            self._n_pending = 0
            self._pending, self._old = self._pending[:4096].copy(), self._old[:4096].copy()
            return
        size = 2 * len(self._pending)
        pending, old = np.zeros(size, np.int32), np.zeros((size, 16), np.float32)
        pending[: self._n_pending] = self._pending[: self._n_pending]
        old[: self._n_pending] = self._old[: self._n_pending]
        self._pending, self._old = pending, old

    def _pending_limit(self) -> int:
        """Cells that may be queued before the next refresh sums every cell afresh instead."""
        return min(_PENDING_MOST, max(_PENDING_FLOOR, int(_PENDING_SHARE * self._n)))

    def _grow_blocks(self) -> None:
        if self._n_blocks >= len(self._block_keys):
            capacity = int(len(self._block_keys) * 1.5) + 256
            keys = np.zeros(capacity, np.int64)
            keys[: self._n_blocks] = self._block_keys[: self._n_blocks]
            cells = np.full((capacity, 64), -1, np.int32)
            cells[: self._n_blocks] = self._block_cells[: self._n_blocks]
            self._block_keys, self._block_cells = keys, cells
        size = _table_size(len(self._block_keys))
        if size > len(self._table_keys):
            self._table_keys, self._table_blocks = _cells.rebuild_table(self._block_keys, self._n_blocks, size)

    @property
    def cells(self) -> int:
        return self._n

    @property
    def frames(self) -> int:
        return self._frames

    @property
    def nbytes(self) -> int:
        """Bytes held by the cell arrays and the hash table (capacity included)."""
        arrays = [getattr(self, name) for name in _CELL_ARRAYS]
        arrays += [self._block_keys, self._block_cells, self._table_keys, self._table_blocks, self._pending, self._old]
        return int(sum(a.nbytes for a in arrays))

    def integrate(
        self,
        points: ArrayLike,
        covariances: ArrayLike,
        *,
        pose: ArrayLike | None = None,
        confidence: ArrayLike | None = None,
        viewpoint: ArrayLike | None = None,
        sensor: str | None = None,
        pose_covariance: ArrayLike | None = None,
    ) -> IntegrationReport:
        """Fuse one frame: points (N, 3) and noise covariances (N, 3, 3), in the world frame, or in the sensor
        frame when ``pose`` (4x4 T_world_sensor) is given. confidence: optional (N,) per-observation confidence
        in [0, 1] for the fidelity weights. viewpoint: sensor position (3,), which normals are turned to face
        (default: the pose's translation, else the origin). pose_covariance: optional (6, 6) covariance of the
        pose (a left perturbation (omega, t) in the world frame, e.g. ``TrackingResult.covariance``): each
        point's covariance gains J Sigma_pose J^T (``poses.pose_point_covariances``), so that a weakly
        constrained frame is fused with less weight.

        Everything is validated before anything changes: on ValueError the cloud is as it was.
        """
        start = time.perf_counter()
        pts = _as_array(points, "points", (-1, 3))
        cov = _as_array(covariances, "covariances", (len(pts), 3, 3))
        conf = np.ones(len(pts)) if confidence is None else _as_array(confidence, "confidence", (len(pts),))
        origin = np.zeros(3)
        if pose is not None:
            matrix = check_rigid(pose, "pose")
            rotation, translation = matrix[:3, :3], matrix[:3, 3].copy()
            pts = pts @ rotation.T + translation
            cov = np.ascontiguousarray(np.einsum("ij,njk,lk->nil", rotation, cov, rotation, optimize=True))
            origin = translation
        if pose_covariance is not None:
            cov = np.ascontiguousarray(cov + pose_point_covariances(pts, pose_covariance, name="pose_covariance"))
        if viewpoint is not None:
            origin = np.asarray(viewpoint, dtype=np.float64).reshape(3)
            if not np.isfinite(origin).all():
                raise ValueError("viewpoint must be a finite (3,) position")
        weights = np.empty(len(pts))
        index, problem = _cells.prepare_frame(pts, cov, conf, self.fidelity, REFERENCE_VARIANCE, weights)
        if index >= 0:
            raise ValueError(f"{_PROBLEMS[problem].format(i=index)}; nothing was integrated")
        if self._n + len(pts) > (1 << 31) - 1:
            raise ValueError("the fused cloud would exceed 2^31 cells")
        extent = np.abs(pts).max(initial=0.0) / self.voxel_size
        if extent >= (1 << 20) - 1:
            raise ValueError(f"points lie {extent * self.voxel_size:.0f} m from the origin, beyond the voxel grid")

        with self._lock:
            before = self._n
            frame = self._frames
            n_touched = self._accumulate_locked(pts, cov, weights, frame, origin)
            self._frames += 1
            cells = self._n
            pending = self._n_pending
        return IntegrationReport(
            frame=frame,
            points=len(pts),
            new_cells=cells - before,
            touched_cells=int(n_touched),
            pending_cells=int(pending),
            cells=cells,
            seconds=time.perf_counter() - start,
            sensor=sensor,
        )

    def _accumulate_locked(
        self, pts: FloatArray, cov: FloatArray, weights: FloatArray, frame: int, origin: FloatArray
    ) -> int:
        """Add weighted observations to their cells (growing the arrays as needed); returns the cells touched.

        The cells queued for the next refresh keep their sums as they were (``_old``), so that the refresh can
        take their old terms out of their neighbours' sums; when more would be queued than ``_PENDING_SHARE`` of
        the cells (between ``_PENDING_FLOOR`` and ``_PENDING_MOST``), the next refresh sums every cell afresh."""
        done, n_touched = 0, 0
        while True:
            done, self._n_blocks, self._n, n_touched, self._n_pending = _cells.accumulate(
                pts, cov, weights, done, 1.0 / self.voxel_size, frame, self._table_keys, self._table_blocks,
                self._block_keys, self._block_cells, self._n_blocks, self._keys, self._n, self._count,
                self._last_frame, self._w, self._w2, self._s1, self._m2, self._omega, n_touched,
                self._normals, origin, self._queued, self._pending, self._n_pending,
                not self._rebuild, self._old,
            )  # fmt: skip
            if done == len(pts):
                return int(n_touched)
            if not self._rebuild and self._n_pending >= len(self._pending):
                self._grow_pending()
            elif self._n >= len(self._keys):
                self._grow_cells()
            else:
                self._grow_blocks()

    def cell_table(self, *, order: int = 0, frame_offset: int = 0) -> CellTable:
        """The cells' sums as a :class:`fusion.cell_tables.CellTable` sorted by key (a copy, O(cells)).

        The orientation hints are the cells' current normals: for a cloud not refreshed since its cells were
        created, the direction to their first viewpoint; after a refresh, a normal on the same side. ``order``
        is the rank stored with the hints (merges keep the lowest); ``frame_offset`` is added to last_frame.
        """
        with self._lock:
            n = self._n
            rows = np.argsort(self._keys[:n], kind="stable")
            keys, w, s1c = self._keys[:n][rows], self._w[:n][rows], self._s1[:n][rows]
            centres = (_cells.unpack(keys) + 0.5) * self.voxel_size
            return CellTable(
                keys=keys,
                count=self._count[:n][rows],
                w=w,
                w2=self._w2[:n][rows].astype(np.float64),
                s1=s1c + w[:, None] * centres,
                m2=self._m2[:n][rows] + _outer6(s1c, w),
                omega=self._omega[:n][rows].astype(np.float64),
                last_frame=(self._last_frame[:n][rows] + np.int32(frame_offset)).astype(np.int32),
                hint=self._normals[:n][rows],
                order=np.full(n, order, np.int32),
                voxel_size=self.voxel_size,
            )

    @classmethod
    def from_table(
        cls,
        table: CellTable,
        *,
        kernel_sigma_m: float | None = None,
        noise_aware: bool = True,
        fidelity: bool = True,
    ) -> FusedCloud:
        """A fused cloud holding the cells of ``table`` (their fits are computed on the next read), as if its
        observations had been integrated here; integrating more frames goes on from there."""
        cloud = cls(table.voxel_size, kernel_sigma_m=kernel_sigma_m, noise_aware=noise_aware, fidelity=fidelity,
                    initial_cells=len(table) + 16)  # fmt: skip
        n = len(table)
        if n == 0:
            return cloud
        centres = np.asarray((table.voxels + 0.5) * table.voxel_size, dtype=np.float64)
        with cloud._lock:
            # inserting one weightless observation per cell creates the cells in table order: slot i = row i
            cloud._accumulate_locked(centres, np.zeros((n, 3, 3)), np.zeros(n), 0, np.zeros(3))
            if cloud._n != n or not np.array_equal(cloud._keys[:n], table.keys):
                raise ValueError("the cell table's keys are not unique cells of its voxel grid")
            cloud._count[:n] = table.count
            cloud._w[:n] = table.w
            cloud._w2[:n] = table.w2
            s1c = table.s1 - table.w[:, None] * centres
            cloud._s1[:n] = s1c
            cloud._m2[:n] = table.m2 - _outer6(s1c, table.w)
            cloud._omega[:n] = table.omega
            cloud._last_frame[:n] = table.last_frame
            cloud._normals[:n] = table.hint
            cloud._rebuild = True  # the pending cells' old sums were of the weightless placeholders
            cloud._frames = int(table.last_frame.max()) + 1
        return cloud

    def refresh(
        self,
        *,
        min_change: float = 0.0,
        run_kernel: Callable[[Callable[[], int]], int] | None = None,
        keep_buffers: bool = False,
    ) -> int:
        """Recompute C_i, normals and lambda_i of the cells touched since the last refresh and of the cells
        within the kernel's reach of them; returns how many cells were recomputed.

        Integration goes on meanwhile: the refresh works on a copy of the cells' moments taken when it starts and
        puts the statistics back when done (frames fused meanwhile are queued for the next one); readers see the
        statistics of the last finished refresh. One refresh runs at a time.

        min_change: defer the touched cells whose moments changed by less than this since they were queued
        (``_moment_change``: relative weight, mean shift and spread in kernel sigmas): their change reaches no
        cell's statistics yet and they stay queued, so a later refresh takes in all of it. 0 (the default)
        takes in every change: the statistics are then exactly those of the cells' moments. A live view uses a
        small value (``service.pipeline.LIVE_MIN_CHANGE``): a cell seen in many frames changes little with each.

        run_kernel: how the kernel (the part without the lock) is run, given the call that runs it: None runs it
        on this thread; a live refresh runs it on a thread of lower priority, so that taking and putting back the
        statistics, under the lock, keep this thread's.

        keep_buffers: keep the buffers the moments were copied into for the next refresh (a live one, while frames
        keep coming: ~80 bytes a cell), so that the copy under the lock writes to pages already mapped; without,
        they are let go.
        """
        if not min_change >= 0:
            raise ValueError(f"min_change must be >= 0, got {min_change}")
        with self._refresh_lock:
            with self._lock:
                job = self._begin_refresh(min_change=float(min_change), copy=True)
            try:
                if job is None:
                    return 0
                done = job.run() if run_kernel is None else run_kernel(job.run)
                with self._lock:
                    self._finish_refresh(job)
                return done
            finally:
                if not keep_buffers:  # also when there was nothing to refresh, or the kernel failed
                    self._refresh_buffers.clear()

    def _refresh_locked(self) -> int:
        """Refresh in place while holding both locks (a refreshed snapshot): every change taken in."""
        job = self._begin_refresh(min_change=0.0, copy=False)
        if job is None:
            return 0
        done = job.run()
        self._finish_refresh(job)
        return done

    def _begin_refresh(self, *, min_change: float, copy: bool) -> _RefreshJob | None:
        """Take the queued cells for a refresh (those deferred stay queued) and, with ``copy``, a copy of what the
        kernel reads and writes: from here on, a cell touched again is queued afresh with its sums as they are in
        that copy. Under the cloud's lock."""
        if self._n == 0 or (self._n_pending == 0 and not self._rebuild):
            return None
        n, rebuild = self._n, self._rebuild
        if rebuild:
            self._queued[:n] = 0
            pending, old = self._pending[:0], self._old[:0]
            kept, kept_old = pending, old
        else:
            pending, old = self._pending[: self._n_pending], self._old[: self._n_pending]
            material = np.ones(len(pending), bool)
            if min_change > 0:
                change = self._moment_change(pending, old)
                material = change >= min_change
                room = self._pending_limit() // 2  # deferred cells never fill the queue towards a rebuild
                if len(pending) - int(material.sum()) > room:  # keep deferred only the least changed
                    material[np.argsort(change, kind="stable")[room:]] = True
            kept, kept_old = pending[~material].copy(), old[~material].copy()
            pending, old = pending[material].copy(), np.ascontiguousarray(old[material])
        deferred_row = np.full(n, -1, np.int32)
        deferred_row[kept] = np.arange(len(kept), dtype=np.int32)
        self._queued[pending] = 0
        self._pending[: len(kept)], self._old[: len(kept)] = kept, kept_old
        self._n_pending = len(kept)
        self._rebuild = False
        blocks = self._n_blocks

        def take(array: NDArray[T]) -> NDArray[T]:
            return array.copy() if copy else array

        def moments(name: str, array: NDArray[T]) -> NDArray[T]:  # the large ones, into the kept buffers
            return self._copy_for_refresh(name, array) if copy else array

        # copied under the lock: only what fusion writes meanwhile (the moments, the hash and the blocks). The cells'
        # keys, sums, normals and lambda (rows below n) change only when a refresh puts its statistics back, and one
        # refresh runs at a time: the job copies them outside the lock (``run``), from views of the arrays now
        return _RefreshJob(
            n=n, frames=self._frames, new_from=self._new_from, rebuild=rebuild, pending=pending, old=old,
            deferred_row=deferred_row, deferred_old=kept_old, table_keys=take(self._table_keys),
            table_blocks=take(self._table_blocks), block_keys=take(self._block_keys[:blocks]),
            block_cells=moments("block_cells", self._block_cells[:blocks]), keys=self._keys[:n],
            w=moments("w", self._w[:n]), s1=moments("s1", self._s1[:n]), m2=moments("m2", self._m2[:n]),
            omega=moments("omega", self._omega[:n]), sums=self._sums[:n],
            normals=self._normals[:n], variation=self._variation[:n], copied=copy,
            voxel_size=self.voxel_size, kernel_sigma_m=self.kernel_sigma_m, cutoff=self.cutoff,
            noise_aware=self.noise_aware,
        )  # fmt: skip

    def _copy_for_refresh(self, name: str, array: NDArray[T]) -> NDArray[T]:
        """A copy of ``array`` in the refresh's buffer ``name`` (grown by a quarter when too small): pages written
        before cost no faults, which on a large cloud take as long as the copy itself (under the lock)."""
        buffer = self._refresh_buffers.get(name)
        if (
            buffer is None
            or len(buffer) < len(array)
            or buffer.shape[1:] != array.shape[1:]
            or buffer.dtype != array.dtype
        ):
            buffer = np.empty((int(len(array) * 1.25) + 1024, *array.shape[1:]), array.dtype)
            self._refresh_buffers[name] = buffer
        copied: NDArray[T] = buffer[: len(array)]
        np.copyto(copied, array)
        return copied

    def _finish_refresh(self, job: _RefreshJob) -> None:
        """Put a refresh's statistics in place (under the cloud's lock): the cells that existed when it began."""
        if job.copied:  # the arrays may have grown meanwhile: the same slots of the current ones
            n = job.n
            self._sums[:n], self._normals[:n], self._variation[:n] = job.sums, job.normals, job.variation
        self._epoch_frame = job.frames
        self._new_from = job.n
        self._refreshes += 1
        self._mean_confidence = float(np.mean(1.0 - 3.0 * self._variation[: job.n]))

    def _moment_change(self, slots: NDArray[np.int32], old: NDArray[np.float32]) -> FloatArray:
        """(P,) how much each queued cell's moments moved since it was queued (``_cells.moment_change``: the largest
        of its weight's relative growth, its mean's shift over the kernel sigma, and the change of its spread and of
        its mean noise over sigma^2; 1 for a cell new since). Compiled: it runs under the lock, at a refresh's start
        (numpy took 16 ms for 96 k queued cells)."""
        return _cells.moment_change(slots, old, self._w, self._s1, self._m2, self._omega, self.kernel_sigma_m)

    @property
    def deferred_cells(self) -> int:
        """Cells whose latest changes the statistics do not hold yet (left by a refresh with ``min_change``)."""
        return 0 if self._rebuild else self._n_pending

    @property
    def mean_confidence(self) -> float | None:
        """The cells' mean confidence (1 - 3 lambda) at the last refresh; None before any."""
        return self._mean_confidence

    def confidence_summary(self, threshold: float) -> tuple[float | None, float | None, int, int]:
        """(mean confidence, share of cells at or above ``threshold``, cells counted, stale frames) over the cells
        that have statistics, as of the last refresh (``stale_frames`` ago): one pass over one array, no copy of
        the cloud (what a live view polls). Mean and share are None before any refresh."""
        with self._lock:
            confidence = 1.0 - 3.0 * self._variation[: self._new_from]
            stale = self._frames - self._epoch_frame
            if len(confidence) == 0:
                return None, None, 0, stale
            share = float(np.count_nonzero(confidence >= threshold)) / len(confidence)
            return float(confidence.mean()), share, len(confidence), stale

    def _sample_blocks(self, rng: np.random.Generator, blocks: int, *, whole: bool) -> tuple[Any, ...] | None:
        """The cells of ``blocks`` blocks drawn at random, their lambda now (``_cells.sample_variation``) and their
        confidence as of the last refresh, plus that refresh's confidences: (cells, blocks in the cloud, frames,
        cells refreshed, (R,) confidences then, (B, 64) lambda now, (B, 64) slots, (B, 64) confidence then or NaN).
        The blocks are taken ``_ESTIMATE_CHUNK`` at a time, each under the lock, so that fusion waits for one chunk
        at most, never for the whole sample (with ``whole``: all under the lock at once). None when a refresh
        finished meanwhile (the confidences then would mix two refreshes); () for an empty cloud."""
        # with ``whole`` the lock is held throughout (outer), else taken for the counts and for each chunk (inner)
        outer, inner = (self._lock, contextlib.nullcontext()) if whole else (contextlib.nullcontext(), self._lock)
        with outer:
            with inner:
                population, cells, frames, refreshed = self._n_blocks, self._n, self._frames, self._new_from
                generation = self._refreshes
            if cells == 0:
                return ()
            drawn = np.arange(population) if population <= blocks else np.sort(rng.choice(population, blocks, False))
            chosen = drawn.astype(np.int32)
            step = len(chosen) if whole else _ESTIMATE_CHUNK
            parts: list[tuple[NDArray[np.float32], NDArray[np.int32], FloatArray]] = []
            for start in range(0, len(chosen), step):
                part = chosen[start : start + step]
                with inner:
                    if self._refreshes != generation:
                        return None
                    variation = _cells.sample_variation(
                        part, self._table_keys, self._table_blocks, self._block_keys, self._block_cells,
                        self._keys, self._w, self._s1, self._m2, self._omega, self.voxel_size, self.kernel_sigma_m,
                        self.cutoff, self.noise_aware,
                    )  # fmt: skip
                    slots = self._block_cells[part]
                    then = 1.0 - 3.0 * self._variation[slots].astype(np.float64)
                parts.append((variation, slots, np.where((slots >= 0) & (slots < refreshed), then, np.nan)))
            # rows below ``refreshed`` change only when a refresh finishes: read outside the lock, then checked
            before = 1.0 - 3.0 * self._variation[:refreshed].astype(np.float64)
            if self._refreshes != generation:
                return None
        return (
            cells, population, frames, refreshed, before, np.concatenate([v for v, _, _ in parts]),
            np.concatenate([k for _, k, _ in parts]), np.concatenate([b for _, _, b in parts]),
        )  # fmt: skip

    def estimate_confidence(
        self, threshold: float, *, blocks: int = 256, seed: int | None = None
    ) -> ConfidenceEstimate | None:
        """What ``confidence_summary(threshold)`` would say after an exact refresh now, estimated from ``blocks``
        of the cloud's blocks drawn at random (all of them when it has no more), without refreshing: their cells'
        kernel sums are taken afresh from the current moments (``_cells.sample_variation``) under the lock, and
        nothing is written. None for an empty cloud.

        A difference estimator: the exact total as of the last refresh (every cell's confidence then; for a cell new
        since, the mean then) plus the sampled cells' change from it, scaled to the cloud (ratio estimator over the
        blocks). A cell's confidence changes less than it varies from cell to cell, so the standard errors are
        smaller than a plain sample mean's; the coverage likewise, with each cell's indicator. A live view reads it
        while the refresh lags (13 ms for 128 blocks on 2 cores, against 2.2 s to bring 500 k cells 15 frames behind
        up to date: docs/BENCHMARKS.md, "Live confidence estimate")."""
        if not np.isfinite(threshold):
            raise ValueError(f"threshold must be finite, got {threshold}")
        if blocks < 2:
            raise ValueError(f"blocks must be >= 2 (a standard error needs two), got {blocks}")
        rng = np.random.default_rng(seed)
        for attempt in range(_ESTIMATE_ATTEMPTS):
            taken = self._sample_blocks(rng, blocks, whole=attempt == _ESTIMATE_ATTEMPTS - 1)
            if taken is not None:
                break
        if not taken:  # an empty cloud (the last try, under the lock throughout, is never None)
            return None
        cells, population, frames, refreshed, before, variation, slots, sampled_before = taken
        held = slots >= 0
        counts = held.sum(axis=1).astype(np.float64)
        now = 1.0 - 3.0 * variation.astype(np.float64)
        new = np.isnan(sampled_before)  # cells new since the last refresh (and empty slots)
        mean_then = float(before.mean()) if refreshed else 0.0  # what a cell new since is taken to have had
        share_then = float(np.mean(before >= threshold)) if refreshed else 0.0

        def difference(value_now: FloatArray, value_then: FloatArray, total_then: float) -> tuple[float, float]:
            change, se = _ratio_estimate(np.where(held, value_now - value_then, 0.0).sum(axis=1), counts, population)
            return total_then / cells + change, se

        mean, mean_se = difference(
            now, np.where(new, mean_then, sampled_before), float(before.sum()) + mean_then * (cells - refreshed)
        )
        share, share_se = difference(
            (now >= threshold).astype(np.float64),
            np.where(new, share_then, sampled_before >= threshold),
            float(np.count_nonzero(before >= threshold)) + share_then * (cells - refreshed),
        )
        return ConfidenceEstimate(
            mean_confidence=mean, mean_confidence_se=mean_se, coverage=share, coverage_se=share_se,
            sampled_cells=int(counts.sum()), cells=cells, frames=frames,
        )  # fmt: skip

    @property
    def refreshes(self) -> int:
        """How many refreshes of the statistics have finished: a view of them (``snapshot(refresh=False)``) changes
        only in the cells' positions, weights and counts until this changes."""
        return self._refreshes

    @property
    def stale_frames(self) -> int:
        """Frames fused since the statistics (C_i, normals, lambda_i) were last refreshed."""
        return self._frames - self._epoch_frame

    def cell_means(self) -> tuple[FloatArray, FloatArray]:
        """(positions (N, 3), weights (N,)): every cell's fidelity-weighted mean position and its fidelity W,
        those fused since the last refresh included (what tracking renders; no statistics are computed)."""
        with self._lock:
            n = self._n
            keys, w, s1 = self._keys[:n].copy(), self._w[:n].copy(), self._s1[:n].copy()
        return self._positions(keys, s1, w), w

    def _positions(self, keys: NDArray[np.int64], s1: FloatArray, w: FloatArray) -> FloatArray:
        """(N, 3) the cells' mean positions: cell centre plus the mean offset of their observations."""
        return np.asarray((_cells.unpack(keys) + 0.5) * self.voxel_size + s1 / w[:, None])

    def surface(self, *, refresh: bool = True) -> SurfaceView:
        """The cells' positions, normals and noise covariances as ``snapshot(refresh=refresh)`` would give them,
        without the rest (no local covariances, no statistics but the normals: 18 ms on 1 M cells, a snapshot 191 ms;
        docs/BENCHMARKS.md, "Next views")."""
        if refresh:  # on a copy first: fusion goes on while the kernel runs
            self.refresh()
        with self._refresh_lock if refresh else contextlib.nullcontext(), self._lock:
            if refresh:
                self._refresh_locked()  # what was fused meanwhile (usually nothing)
            n = self._n if refresh else self._new_from
            # computed in one pass under the lock: cheaper than copying the moments out first
            positions, normals, covariance6 = _cells.surface_arrays(
                n, self._keys, self._s1, self._w, self._w2, self._omega, self._normals, self.voxel_size
            )
        for array in (positions, normals, covariance6):
            array.setflags(write=False)
        return SurfaceView(positions=positions, normals=normals, covariance6=covariance6, voxel_size=self.voxel_size)

    def _statistics_rows(self, n: int) -> tuple[NDArray[np.int64], tuple[NDArray[np.float32], ...]]:
        """Copies of the first ``n`` cells' keys, and of their normals, kernel sums and lambda."""
        return self._keys[:n].copy(), (self._normals[:n].copy(), self._sums[:n].copy(), self._variation[:n].copy())

    def snapshot(self, *, refresh: bool = True) -> CloudSnapshot:
        """An immutable copy of the current cells (O(cells)); integration may go on meanwhile.

        refresh: bring the statistics up to date first (the cost of the cells touched since the last refresh), on a
        copy of the moments as ``refresh()`` does, so that integration goes on meanwhile; only what was fused during
        it is refreshed under the lock. With False (cheap: what a live view reads while frames keep coming), the
        statistics are those of the last refresh, ``stale_frames`` frames ago, and the snapshot holds only the cells
        that existed then (with their current positions, weights and counts): cells created since have no
        statistics yet.
        """
        if refresh:  # on a copy first: fusion goes on while the kernel runs
            self.refresh()
        for attempt in range(_SNAPSHOT_ATTEMPTS):
            # under the lock only what fusion writes (the moments, counts); the keys and statistics (rows below n)
            # change only when a refresh puts its statistics back: with the refresh lock held none can, without it
            # one that did meanwhile shows in the count of refreshes, and the copy is taken again (at the last
            # try, all under the lock)
            whole = not refresh and attempt == _SNAPSHOT_ATTEMPTS - 1
            with self._refresh_lock if refresh else contextlib.nullcontext():
                with self._lock:
                    if refresh:
                        self._refresh_locked()  # what was fused meanwhile (usually nothing)
                    n = self._n if refresh else self._new_from
                    w = self._w[:n].copy()
                    s1 = self._s1[:n].copy()
                    omega = self._omega[:n].copy()
                    w2 = self._w2[:n].copy()
                    count = self._count[:n].copy()
                    last = self._last_frame[:n].copy()
                    frames = self._frames
                    stale = self._frames - self._epoch_frame
                    generation = self._refreshes
                    if whole:
                        snap_keys, (normals, sums, variation) = self._statistics_rows(n)
                if not whole:
                    snap_keys, (normals, sums, variation) = self._statistics_rows(n)
            if refresh or whole:
                break
            with self._lock:
                if self._refreshes == generation:
                    break
        # outside the lock (integration goes on): from the copies, the cells' moments and sums as they were
        local = _cells.local_covariances(n, sums, w, s1, omega, self.kernel_sigma_m, self.noise_aware)
        # positions and noise covariances as surface() computes them (one formula for both)
        positions, normals, covariance6 = _cells.surface_arrays(
            n, snap_keys, s1, w, w2, omega, normals, self.voxel_size
        )
        arrays: list[NDArray[Any]] = [positions, normals, local, covariance6, w, variation, count, last, snap_keys]
        for array in arrays:
            array.setflags(write=False)
        return CloudSnapshot(
            positions=positions,
            normals=normals,
            local_covariance6=local,
            covariance6=covariance6,
            fidelity=w,
            variation=variation,
            count=count,
            last_frame=last,
            keys=snap_keys,
            voxel_size=self.voxel_size,
            kernel_sigma_m=self.kernel_sigma_m,
            cutoff=self.cutoff,
            frames=frames,
            stale_frames=stale,
        )


_CELL_ARRAYS: tuple[str, ...] = ("_keys", "_count", "_last_frame", "_w", "_w2", "_s1", "_m2", "_omega")
_CELL_ARRAYS += ("_normals", "_variation", "_sums", "_queued")
_PENDING_FLOOR = 1 << 16
# a live estimate takes its blocks this many at a time under the lock (~5 ms each on 2 cores at 1 cm); after as many
# tries that a refresh finished during, it takes them all at once
_ESTIMATE_CHUNK = 32
_ESTIMATE_ATTEMPTS = 3
_SNAPSHOT_ATTEMPTS = 3  # likewise a snapshot without refresh, copying the cells' statistics outside the lock
_PENDING_MOST = 1 << 19  # 32 MB of old sums at most; beyond, a refresh sums everything afresh
# beyond this share of the cells queued, the next refresh sums every cell afresh. Without deferring, 0.25 and 0.75
# cost the same on a live replay at 1 cm (benchmarks/bench_refresh_policy.py, docs/BENCHMARKS.md); a refresh that
# defers (min_change) needs the deferred cells' old sums kept, and a rebuild would take in every change
_PENDING_SHARE = 1.0
_FILL = {"_last_frame": -1, "_variation": 1.0 / 3.0}


def _ratio_estimate(totals: ArrayLike, counts: FloatArray, population: int) -> tuple[float, float]:
    """(r, se): r = sum(totals) / sum(counts) over m clusters drawn without replacement from ``population``, and its
    standard error sqrt((1 - m / M) / (m mean(counts)^2) * sum((t_k - r c_k)^2) / (m - 1)) (Cochran, Sampling
    Techniques, 3rd ed., Eq. 6.9 with the cluster totals)."""
    t = np.asarray(totals, dtype=np.float64)
    m = len(counts)
    r = float(t.sum() / counts.sum())
    if m >= population:  # every cluster drawn: r is exact
        return r, 0.0
    spread = float(np.sum((t - r * counts) ** 2)) / (m - 1)
    variance = max(0.0, 1.0 - m / population) / (m * float(counts.mean()) ** 2) * spread
    return r, float(np.sqrt(variance))


def statistics_reach(kernel_sigma_m: float, *, voxel_size: float, cutoff: float) -> int:
    """Rings of cells around a cell that may hold a mean within ``cutoff * kernel_sigma_m`` of its mean (means
    lie anywhere in their cells: one ring more than the distance in cells); ValueError beyond ``MAX_REACH``."""
    reach = int(np.floor(cutoff * kernel_sigma_m / voxel_size)) + 1
    if reach > MAX_REACH:
        raise ValueError(
            f"kernel_sigma_m = {kernel_sigma_m:g} m reaches {reach} cells of {voxel_size:g} m at cutoff {cutoff:g}; "
            f"at most {MAX_REACH} (a refresh visits (2 reach + 1)^3 cells per cell): use a smaller sigma or larger "
            "cells"
        )
    return reach


def _block_keys(cell_keys: NDArray[np.int64]) -> NDArray[np.int64]:
    """The keys of the 4x4x4 blocks holding the cells ``cell_keys`` (``_cells._split``'s packing)."""
    return np.asarray(
        ((cell_keys >> 44) << 38) | (((cell_keys >> 23) & _BLOCK_MASK) << 19) | ((cell_keys >> 2) & _BLOCK_MASK)
    )


_BLOCK_MASK = (1 << 19) - 1


def _table_size(blocks: int) -> int:
    """Buckets for ``blocks`` entries at most half full: a power of two."""
    return 1 << max(4, int(np.ceil(np.log2(max(2 * blocks, 16)))))


_PROBLEMS = {
    1: "point {i} is NaN or inf",
    2: "covariance {i} contains NaN or inf",
    3: "covariance {i} is not symmetric",
    4: "covariance {i} is not positive semi-definite",
    5: "covariance {i} is zero: fidelity weights need a positive noise variance",
    6: "confidence {i} is outside [0, 1] or not finite",
}


def _as_array(values: ArrayLike, name: str, shape: tuple[int, ...]) -> FloatArray:
    """C-contiguous float64 array of ``shape`` (-1 = any length), or ValueError naming it."""
    try:
        array = np.ascontiguousarray(values, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a numeric array of shape {shape}: {exc}") from None
    if array.ndim == 1 and array.size == 0 and len(shape) > 1:
        array = array.reshape((0, *shape[1:]))
    expected = tuple(array.shape[0] if (d == -1 and k == 0) else d for k, d in enumerate(shape))
    if array.shape != expected:
        raise ValueError(f"{name} must have shape {expected}, got {array.shape}")
    return array
