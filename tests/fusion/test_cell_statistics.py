"""The fused cloud's lambda_i is the paper's statistic: Eq. 3 / Eq. 8 evaluated literally on the raw observations.

The reference (``fusion.reference.reference_covariance_at``) sums over every raw observation, with the kernel
phi of Eq. 11 at the snapshot's ``kernel_sigma_m``, at each cell's mean; the cells only ever see their moments.
Before issue 16 a cell's C_i came from its neighbours' means only (its own scatter thrown away) with a kernel
sqrt(2) wider: 2 mm of noise at 5 mm cells gave a mean confidence of 0.60 where Eq. 3 gives 0.39, and fusing a
surface again raised its confidence.
"""

from __future__ import annotations

import itertools
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from fusion import CloudSnapshot, FusedCloud
from fusion.fused_cloud import REFERENCE_VARIANCE
from fusion.reference import reference_covariance_at
from ingest import frame_to_points, open_source
from ingest.sample_data import DEFAULT_RECORDING, sample_path

SIZES = (0.005, 0.01, 0.02)


def plane(rng: np.random.Generator, n: int, noise: float, *, z: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """n observations of the plane at height z, 0.4 m square, with isotropic noise (reported as it is)."""
    points = np.c_[rng.uniform(-0.2, 0.2, size=(n, 2)), z + rng.normal(0.0, noise, n)]
    return points, np.tile(np.eye(3) * noise**2, (n, 1, 1))


def literal_variation(
    snapshot: CloudSnapshot,
    points: np.ndarray,
    covariances: np.ndarray,
    rows: np.ndarray,
    *,
    noise_aware: bool = True,
    fidelity: bool = True,
) -> np.ndarray:
    """lambda of Eq. 8 (Eq. 3 without noise) at the means of the cells ``rows``, summed over the raw
    observations within 3 sigma, with each observation's fidelity weight (Sec. 6.2) and, as the noise of the
    cell's mean, the weighted mean noise of its own observations."""
    sigma = snapshot.kernel_sigma_m
    weights = REFERENCE_VARIANCE * 3.0 / np.trace(covariances, axis1=1, axis2=2) if fidelity else np.ones(len(points))
    tree = cKDTree(points)
    own_cell = np.floor(points / snapshot.voxel_size).astype(np.int64)
    out = np.empty(len(rows))
    for k, (row, near) in enumerate(
        zip(rows, tree.query_ball_point(snapshot.positions[rows], 3.0 * sigma), strict=True)
    ):
        near = np.asarray(near)
        x = snapshot.positions[row]
        if noise_aware:
            mine = np.all(own_cell == snapshot.voxels[row], axis=1)
            x_cov = np.einsum("n,nab->ab", weights[mine], covariances[mine]) / weights[mine].sum()
            C = reference_covariance_at(
                x, points[near], sigma=sigma, weights=weights[near], covariances=covariances[near], x_covariance=x_cov
            )
        else:
            C = reference_covariance_at(x, points[near], sigma=sigma, weights=weights[near])
        eig = np.linalg.eigvalsh(C)
        out[k] = eig[0] / eig.sum()
    return out


def inner_rows(snapshot: CloudSnapshot, *, half: float = 0.2, at_most: int = 400) -> np.ndarray:
    """Cells of the plane's own layer away from its rim (where the kernel sees the whole surface)."""
    margin = 4 * snapshot.kernel_sigma_m
    inner = np.all(np.abs(snapshot.positions[:, :2]) < half - margin, axis=1)
    rows = np.flatnonzero(inner & (snapshot.count >= 3))
    return rows[np.linspace(0, len(rows) - 1, min(at_most, len(rows))).astype(int)]


def fused(points: np.ndarray, covariances: np.ndarray, voxel: float, **options: bool) -> CloudSnapshot:
    cloud = FusedCloud(voxel, **options)
    cloud.integrate(points, covariances, viewpoint=[0, 0, 1])
    return cloud.snapshot()


def test_where_phi_is_exact_the_cells_equal_the_literal_eq_8(rng: np.random.Generator) -> None:
    """Observations that coincide at each cell's centre make both approximations exact (phi taken at the
    senders' means, the kernel centred at the receiver's centre), so the moment form must equal Eq. 8 to storage
    precision: weights, noise terms, kernel and truncation."""
    voxel = 0.01
    sites = np.c_[rng.uniform(-0.1, 0.1, size=(600, 2)), rng.normal(0, 0.002, 600)]
    cells = np.unique(np.floor(sites / voxel).astype(np.int64), axis=0)
    sites = (cells + 0.5) * voxel  # one site per cell, at its centre
    noise = rng.uniform(0.0005, 0.004, len(sites))  # one noise level per cell, several per cloud
    points = np.repeat(sites, 3, axis=0)
    covariances = np.repeat(np.eye(3)[None] * (noise**2)[:, None, None], 3, axis=0)
    snapshot = fused(points, covariances, voxel)
    rows = np.flatnonzero(np.all(np.abs(snapshot.positions[:, :2]) < 0.06, axis=1))
    assert len(rows) > 30
    expected = literal_variation(snapshot, points, covariances, rows)
    np.testing.assert_allclose(snapshot.variation[rows], expected, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("voxel", SIZES)
def test_noisy_planes_match_the_literal_eq_8_per_cell(rng: np.random.Generator, voxel: float) -> None:
    points, covariances = plane(rng, 150_000, 0.002)
    snapshot = fused(points, covariances, voxel)
    rows = inner_rows(snapshot)
    expected = literal_variation(snapshot, points, covariances, rows)
    error = np.abs(snapshot.variation[rows] - expected)
    assert np.median(error) <= 0.05 and np.median(error) < 0.2 * np.median(expected) + 0.01, (
        np.median(error),
        np.median(expected),
    )


def _real_frame_points(frame: object) -> tuple[np.ndarray, np.ndarray]:
    points = frame_to_points(frame, max_depth_m=4.0)  # type: ignore[arg-type]
    return points.points, points.covariances


def _check_real_frame(points: np.ndarray, covariances: np.ndarray) -> float:
    cloud = FusedCloud(0.01)
    cloud.integrate(points, covariances)
    snapshot = cloud.snapshot()
    rows = np.flatnonzero(snapshot.count >= 3)
    rows = rows[np.linspace(0, len(rows) - 1, 400).astype(int)]
    expected = literal_variation(snapshot, points, covariances, rows)
    return float(np.median(np.abs(snapshot.variation[rows] - expected)))


def test_the_shipped_recordings_real_kinect_frame_matches_the_literal_eq_8_per_cell() -> None:
    """The first frame of the shipped DepthAI recording (7-Scenes frame 0; no real OAK depth frame exists to
    test with: ../shared/data/PROVENANCE.md)."""
    frame = next(iter(open_source("recording", path=sample_path(DEFAULT_RECORDING))))
    assert _check_real_frame(*_real_frame_points(frame)) <= 0.05


@pytest.mark.shared_data
def test_another_real_7_scenes_frame_matches_the_literal_eq_8_per_cell(shared_data: Path) -> None:
    """The 60th frame of the 7-Scenes subset, another view than the shipped recording's first."""
    frames = open_source("dataset", path=shared_data / "7scenes-redkitchen-subset", limit=60)
    frame = next(itertools.islice(frames, 59, None))
    assert _check_real_frame(*_real_frame_points(frame)) <= 0.05


@pytest.mark.parametrize("voxel", SIZES)
def test_seeing_a_surface_again_does_not_lower_its_confidence(rng: np.random.Generator, voxel: float) -> None:
    once = fused(*plane(rng, 60_000, 0.002), voxel)
    frames = [plane(rng, 60_000, 0.002) for _ in range(4)]
    four = fused(np.concatenate([f[0] for f in frames]), np.concatenate([f[1] for f in frames]), voxel)
    rows_once, rows_four = inner_rows(once), inner_rows(four)
    # the noise of the statistic itself: the spread of the cells' confidence in one frame, over sqrt(cells)
    spread = float(np.std(once.confidence[rows_once])) / np.sqrt(len(rows_once))
    drop = float(np.mean(once.confidence[rows_once]) - np.mean(four.confidence[rows_four]))
    assert drop <= max(5 * spread, 0.01), (drop, spread)


@pytest.mark.parametrize("voxel", SIZES)
def test_a_2mm_double_sheet_lowers_confidence_at_least_half_as_much_as_eq_3(
    rng: np.random.Generator, voxel: float
) -> None:
    """What a frame fused 2 mm out of register leaves: two sheets. Noise-free statistic (Eq. 3) on both sides."""
    one = plane(rng, 80_000, 0.001)
    two = plane(rng, 80_000, 0.001, z=0.002)
    single = fused(*one, voxel, noise_aware=False, fidelity=False)
    double_points, double_cov = np.r_[one[0], two[0]], np.r_[one[1], two[1]]
    double = fused(double_points, double_cov, voxel, noise_aware=False, fidelity=False)
    rows_single, rows_double = inner_rows(single, at_most=150), inner_rows(double, at_most=150)
    options = {"noise_aware": False, "fidelity": False}
    reference_drop = (
        float(
            np.mean(literal_variation(double, double_points, double_cov, rows_double, **options))
            - np.mean(literal_variation(single, *one, rows_single, **options))
        )
        * 3.0
    )  # confidence = 1 - 3 lambda
    cell_drop = float(np.mean(single.confidence[rows_single]) - np.mean(double.confidence[rows_double]))
    assert reference_drop > 0.005 and cell_drop >= 0.5 * reference_drop, (cell_drop, reference_drop)


def test_refreshing_after_every_frame_equals_one_refresh_and_the_literal_eq_8(rng: np.random.Generator) -> None:
    """The incremental path (each refresh adds the touched cells' terms now minus then to their neighbours) against
    a cloud that sums everything once, and against Eq. 8 literally on all the observations. Frames overlap in
    part, so every refresh has old cells, new cells and cells next to both."""
    frames = []
    for k in range(6):
        points, covariances = plane(rng, 25_000, 0.002 + 0.0005 * k)
        frames.append((points + np.array([0.03 * k, 0.0, 0.0]), covariances))  # each frame shifted 3 cm along x
    stepwise, once = FusedCloud(0.01), FusedCloud(0.01)
    stale = []
    for points, covariances in frames:
        stepwise.integrate(points, covariances, viewpoint=[0, 0, 1])
        once.integrate(points, covariances, viewpoint=[0, 0, 1])
        live = stepwise.snapshot(refresh=False)
        stale.append((live.stale_frames, len(live)))
        stepwise.snapshot()
    # a snapshot without refresh holds the cells of the last refresh, and says how many frames it is behind
    assert stale[0] == (1, 0) and all(frames_behind == 1 for frames_behind, _ in stale)
    assert all(a[1] < b[1] for a, b in itertools.pairwise(stale))
    a, b = stepwise.snapshot(), once.snapshot()
    assert a.stale_frames == 0 and np.array_equal(a.keys, b.keys)
    np.testing.assert_allclose(a.variation, b.variation, rtol=0, atol=1e-5)
    trace = b.local_covariance6[:, [0, 3, 5]].sum(axis=1, keepdims=True)  # float32 sums: relative to each C_i
    assert np.all(np.abs(a.local_covariance6 - b.local_covariance6) <= 1e-4 * trace)
    points = np.concatenate([f[0] for f in frames])
    covariances = np.concatenate([f[1] for f in frames])
    x, y = a.positions[:, 0], a.positions[:, 1]
    inner = (np.abs(x - 0.075) < 0.2) & (np.abs(y) < 0.14) & (a.count >= 3)  # 6 cm (4 sigma) from the rims
    rows = np.flatnonzero(inner)[:: max(1, int(inner.sum()) // 300)]
    error = np.abs(a.variation[rows] - literal_variation(a, points, covariances, rows))
    assert np.median(error) <= 0.05, np.median(error)


def test_deferred_cells_are_taken_in_exactly_once(rng: np.random.Generator) -> None:
    """A live refresh defers the cells that changed little (FusedCloud.refresh's min_change) while new cells beside
    them sum every sender afresh: the deferred ones must enter those sums as they were, so that the refresh that
    takes them in adds their change once. The same plane seen again and again (old cells gaining a few percent a
    frame) while each frame also reaches 2 cm further along x (new cells next to deferred ones); after a full
    refresh the cloud equals one that took in every change each time, and meanwhile it stays close to it."""
    deferring, exact = FusedCloud(0.01), FusedCloud(0.01)
    deferred = []
    for k in range(12):
        points, covariances = plane(rng, 20_000, 0.003)
        points[:, 0] = np.where(points[:, 0] > 0.15, points[:, 0] + 0.02 * k, points[:, 0])
        for cloud in (deferring, exact):
            cloud.integrate(points, covariances, viewpoint=[0, 0, 1])
        deferring.refresh(min_change=0.3)
        exact.refresh()
        deferred.append(deferring.deferred_cells)
        a, b = deferring.snapshot(refresh=False), exact.snapshot(refresh=False)
        assert np.array_equal(a.keys, b.keys)
        assert np.percentile(np.abs(a.variation - b.variation), 99) <= 0.01
    assert deferred[-1] > 0.3 * deferring.cells  # most of the plane changes by less than 30% a frame by then
    final, truth = deferring.snapshot(), exact.snapshot()
    assert deferring.deferred_cells == 0
    np.testing.assert_allclose(final.variation, truth.variation, rtol=0, atol=1e-5)
    trace = truth.local_covariance6[:, [0, 3, 5]].sum(axis=1, keepdims=True)
    assert np.all(np.abs(final.local_covariance6 - truth.local_covariance6) <= 1e-4 * trace)


def test_min_change_must_not_be_negative() -> None:
    with pytest.raises(ValueError, match="min_change"):
        FusedCloud(0.01).refresh(min_change=-0.1)


def test_refreshes_running_while_frames_are_integrated_leave_the_exact_statistics(rng: np.random.Generator) -> None:
    """A live session refreshes on its own thread while fusion goes on: each refresh works on a copy of the moments
    taken when it starts, and cells touched meanwhile are queued for the next one. After a last refresh the cloud
    equals one fed the same frames with no refresh in between."""
    frames = []
    for k in range(16):
        points, covariances = plane(rng, 20_000, 0.002 + 0.0002 * k)
        frames.append((points + np.array([0.015 * k, 0.0, 0.0]), covariances))
    live, once = FusedCloud(0.01), FusedCloud(0.01)
    done = threading.Event()
    refreshes = []

    def refresher() -> None:
        while not done.is_set():
            refreshes.append(live.refresh(min_change=0.2))

    thread = threading.Thread(target=refresher)
    thread.start()
    try:
        for points, covariances in frames:
            live.integrate(points, covariances, viewpoint=[0, 0, 1])
            once.integrate(points, covariances, viewpoint=[0, 0, 1])
            time.sleep(0.01)
    finally:
        done.set()
        thread.join()
    assert sum(1 for r in refreshes if r > 0) >= 3  # refreshes did run between frames
    a, b = live.snapshot(), once.snapshot()
    assert np.array_equal(a.keys, b.keys) and a.stale_frames == 0
    np.testing.assert_allclose(a.variation, b.variation, rtol=0, atol=1e-5)
    trace = b.local_covariance6[:, [0, 3, 5]].sum(axis=1, keepdims=True)
    assert np.all(np.abs(a.local_covariance6 - b.local_covariance6) <= 1e-4 * trace)


def test_a_queued_cells_change_is_the_largest_of_its_relative_moves() -> None:
    """``moment_change`` (what a live refresh defers by), on cells built by hand (sigma 1 cm): the largest of the
    weight's relative growth, the mean's shift over sigma, and the spread's and mean noise's change over sigma^2."""
    from fusion import _cells

    sigma = 0.01
    old = np.zeros((4, 16), np.float32)  # W, sum w (p - c), M2 (xx xy xz yy yz zz), Omega (same order)
    w = np.array([2.0, 2.0, 2.0, 5.0])
    s1 = np.zeros((4, 3))
    m2 = np.zeros((4, 6), np.float32)
    omega = np.zeros((4, 6), np.float32)
    old[0, 0] = 0.0  # new since it was queued: 1
    old[1, 0] = 1.9  # grew by 5%; mean moved 1 mm (0.1 sigma); spread 1.5e-5 m^2 (0.15); noise 2e-5 m^2 (0.2)
    s1[1] = [0.002, 0.0, 0.0]
    m2[1, [0, 3, 5]] = 1e-5
    omega[1, [0, 3, 5]] = [2e-5, 1e-5, 1e-5]
    old[2, 0] = 2.0  # no growth; mean moved from (0, 0, 0) to (3, 4, 0) mm: 5 mm, 0.5 sigma
    s1[2] = [0.006, 0.008, 0.0]
    old[3, 0] = 5.0  # nothing moved but the spread, which shrank from 4e-5 to 1e-5 m^2 (0.3)
    old[3, [4, 7, 9]] = 5 * np.array([2e-5, 1e-5, 1e-5], np.float32)
    m2[3, [0, 3, 5]] = 5 * np.array([0.5e-5, 0.25e-5, 0.25e-5], np.float32)
    change = _cells.moment_change(np.arange(4, dtype=np.int32), old, w, s1, m2, omega, sigma)
    np.testing.assert_allclose(change, [1.0, 0.2, 0.5, 0.3], rtol=1e-5)
