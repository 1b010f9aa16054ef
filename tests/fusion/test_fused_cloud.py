"""FusedCloud: incremental = batch, idempotence of counts, order, fidelity, threads, bad input."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from fusion import CloudSnapshot, FusedCloud
from ingest import frame_to_points, open_source
from ingest.sample_data import DEFAULT_RECORDING, sample_path
from tests.utils.geometry import random_rotation

PLANE_Z = 0.005


def noisy_plane(
    rng: np.random.Generator,
    count: int,
    sigma: float,
    *,
    size: float = 0.2,
    bias: float = 0.0,
    reported_sigma: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Points on z = 5 mm + bias (+ noise sigma) over a size x size square, with matching isotropic covariances.

    5 mm puts the plane in the middle of a layer of 1 cm cells, so noise does not split it across two layers.
    """
    xy = rng.uniform(-size / 2, size / 2, (count, 2))
    z = PLANE_Z + bias + sigma * rng.standard_normal(count)
    cov = np.tile(np.eye(3) * (reported_sigma or sigma) ** 2, (count, 1, 1))
    return np.column_stack([xy, z]), cov


def by_key(snapshot: CloudSnapshot) -> np.ndarray:
    return np.argsort(snapshot.keys)


@pytest.fixture(scope="module")
def kitchen_frames() -> list:
    frames = list(open_source("recording", path=sample_path(DEFAULT_RECORDING)))
    return [frame_to_points(f, stride=2, max_depth_m=4.0) for f in frames[:5]]


def test_the_same_frame_twice_doubles_counts_but_not_positions(rng: np.random.Generator) -> None:
    points, cov = noisy_plane(rng, 20_000, 0.002)
    cloud = FusedCloud(0.01)
    cloud.integrate(points, cov, viewpoint=[0, 0, 1])
    once = cloud.snapshot()
    cloud.integrate(points, cov, viewpoint=[0, 0, 1])
    twice = cloud.snapshot()
    assert len(once) == len(twice) and twice.frames == 2
    assert np.array_equal(twice.count, 2 * once.count)
    assert np.allclose(twice.positions, once.positions, rtol=0, atol=1e-12)
    assert np.allclose(twice.fidelity, 2 * once.fidelity)
    assert np.allclose(twice.covariance6, once.covariance6 / 2, rtol=1e-5)  # the mean of twice as many
    # the paper's lambda is a property of the surface: seeing the same observations again does not change it
    assert np.allclose(twice.variation, once.variation, rtol=0, atol=1e-6)


def test_frame_order_barely_changes_the_result(kitchen_frames: list) -> None:
    forward, backward = FusedCloud(0.02), FusedCloud(0.02)
    for cloud_points in kitchen_frames:
        forward.integrate(cloud_points.points, cloud_points.covariances, viewpoint=cloud_points.viewpoint)
    for cloud_points in reversed(kitchen_frames):
        backward.integrate(cloud_points.points, cloud_points.covariances, viewpoint=cloud_points.viewpoint)
    a, b = forward.snapshot(), backward.snapshot()
    ia, ib = by_key(a), by_key(b)
    assert np.array_equal(a.keys[ia], b.keys[ib])
    assert np.array_equal(a.count[ia], b.count[ib])
    assert np.allclose(a.positions[ia], b.positions[ib], rtol=0, atol=1e-9)
    assert np.allclose(a.variation[ia], b.variation[ib], rtol=0, atol=1e-5)


def test_confidence_holds_under_repeated_observation_and_falls_with_noise(rng: np.random.Generator) -> None:
    def surface_confidence(snap: CloudSnapshot) -> float:
        # the plane's own layer of cells; noise also scatters a few points into the layers next to it
        return float(np.median(snap.confidence[snap.voxels[:, 2] == 0]))

    cloud = FusedCloud(0.01)
    cloud.integrate(*noisy_plane(rng, 5_000, 0.001), viewpoint=[0, 0, 1])
    first = surface_confidence(cloud.snapshot())
    for _ in range(9):
        cloud.integrate(*noisy_plane(rng, 5_000, 0.001), viewpoint=[0, 0, 1])
    # Eq. 3 sums the observations: ten frames of the same surface have the same lambda as one, up to noise
    # (it used to rise, from the scatter of cell means alone, as if seeing a surface again made it flatter)
    assert abs(surface_confidence(cloud.snapshot()) - first) < 0.02, (first, surface_confidence(cloud.snapshot()))

    clean, clean_cov = noisy_plane(rng, 40_000, 0.0005)
    noisy = clean[:, 0] > 0
    clean[noisy, 2] += 0.004 * rng.standard_normal(int(noisy.sum()))
    clean_cov[noisy] = np.eye(3) * 0.004**2
    mixed = FusedCloud(0.01)
    mixed.integrate(clean, clean_cov, viewpoint=[0, 0, 1])
    snap = mixed.snapshot()
    inner = (np.abs(snap.positions[:, 1]) < 0.08) & (snap.voxels[:, 2] == 0)
    quiet = np.median(snap.confidence[inner & (snap.positions[:, 0] < -0.02)])
    loud = np.median(snap.confidence[inner & (snap.positions[:, 0] > 0.02)])
    assert quiet > 0.97 and loud < 0.8, (quiet, loud)


def test_fidelity_weights_keep_a_noisy_frame_from_dragging_the_surface(rng: np.random.Generator) -> None:
    shifts = {}
    for fidelity in (True, False):
        cloud = FusedCloud(0.01, fidelity=fidelity)
        for _ in range(10):
            cloud.integrate(*noisy_plane(rng, 20_000, 0.0005), viewpoint=[0, 0, 1])
        # one frame biased by 2 mm, from a sensor that knows it is 10x noisier than the others
        cloud.integrate(*noisy_plane(rng, 20_000, 0.001, bias=0.002, reported_sigma=0.005), viewpoint=[0, 0, 1])
        snap = cloud.snapshot()
        layer = snap.voxels[:, 2] == 0
        shifts[fidelity] = float(np.median(np.abs(snap.positions[layer, 2] - PLANE_Z)))
    assert shifts[True] < 0.00003  # its weight is (0.5 / 5)^2 = 1 % of a good frame's: ~2 um
    assert shifts[False] > 0.00015  # unweighted, 1 frame in 11 pulls by 2/11 mm


def test_a_pose_transforms_points_and_covariances(rng: np.random.Generator) -> None:
    points, cov = noisy_plane(rng, 5_000, 0.001)
    cov[:, 0, 0] *= 9  # anisotropic, so a wrong rotation of the covariances would show
    pose = np.eye(4)
    pose[:3, :3] = random_rotation(rng, 3)
    pose[:3, 3] = [0.3, -0.2, 1.0]
    a, b = FusedCloud(0.01), FusedCloud(0.01)
    a.integrate(points, cov, pose=pose)
    world = points @ pose[:3, :3].T + pose[:3, 3]
    b.integrate(world, np.einsum("ij,njk,lk->nil", pose[:3, :3], cov, pose[:3, :3]), viewpoint=pose[:3, 3])
    sa, sb = a.snapshot(), b.snapshot()
    assert np.allclose(sa.positions, sb.positions) and np.allclose(sa.covariance6, sb.covariance6)
    assert np.allclose(sa.normals, sb.normals, atol=1e-6)


def test_snapshots_stay_consistent_while_another_thread_integrates(rng: np.random.Generator) -> None:
    frames = [noisy_plane(rng, 10_000, 0.001, size=0.3) for _ in range(20)]
    cloud = FusedCloud(0.01)
    done = threading.Event()

    def integrate_all() -> None:
        for points, cov in frames:
            cloud.integrate(points, cov, viewpoint=[0, 0, 1])
        done.set()

    worker = threading.Thread(target=integrate_all)
    worker.start()
    snapshots = []
    while not done.is_set():
        snapshots.append(cloud.snapshot())
    worker.join()
    snapshots.append(cloud.snapshot())
    assert snapshots[-1].frames == 20
    for snap in snapshots:
        assert int(snap.count.sum()) == 10_000 * snap.frames  # never half a frame
        assert np.isfinite(snap.positions).all() and len(snap.positions) == len(snap.keys)
        with pytest.raises(ValueError):
            snap.positions[0, 0] = 1.0  # read-only


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda p, c: (p[:, :2], c), "points must have shape"),
        (lambda p, c: (p, c[:-1]), "covariances must have shape"),
        (lambda p, c: (np.where(np.arange(len(p))[:, None] == 7, np.nan, p), c), "point 7 is NaN"),
        (lambda p, c: (p, np.where(np.arange(len(p))[:, None, None] == 3, -c, c)), "covariance 3 is not positive"),
        (lambda p, c: (p, c + np.triu(np.ones((3, 3)), 1) * 1e-7), "covariance 0 is not symmetric"),
    ],
)
def test_bad_input_is_rejected_and_the_cloud_is_unchanged(
    rng: np.random.Generator, change: object, message: str
) -> None:
    points, cov = noisy_plane(rng, 2_000, 0.001)
    cloud = FusedCloud(0.01)
    cloud.integrate(points, cov)
    before = cloud.snapshot()
    bad_points, bad_cov = change(points.copy(), cov.copy())  # type: ignore[operator]
    with pytest.raises(ValueError, match=message):
        cloud.integrate(bad_points, bad_cov)
    after = cloud.snapshot()
    assert after.frames == before.frames == 1
    assert np.array_equal(after.positions, before.positions) and np.array_equal(after.count, before.count)


def test_bad_poses_and_parameters(rng: np.random.Generator) -> None:
    points, cov = noisy_plane(rng, 100, 0.001)
    cloud = FusedCloud(0.01)
    for pose in (np.eye(3), np.diag([1.0, 1, -1, 1]), np.diag([2.0, 1, 1, 1])):
        with pytest.raises(ValueError, match="pose"):
            cloud.integrate(points, cov, pose=pose)
    with pytest.raises(ValueError, match="confidence"):
        cloud.integrate(points, cov, confidence=np.full(100, 1.5))
    with pytest.raises(ValueError, match="voxel_size"):
        FusedCloud(0.0)
    assert cloud.frames == 0 and cloud.cells == 0


def test_memory_per_cell_stays_under_220_bytes(rng: np.random.Generator) -> None:
    cloud = FusedCloud(0.002)
    for _ in range(4):
        cloud.integrate(*noisy_plane(rng, 250_000, 0.0005, size=1.0), viewpoint=[0, 0, 1])
    assert cloud.cells > 200_000
    assert cloud.nbytes / cloud.cells <= 220, cloud.nbytes / cloud.cells


def test_maps_of_the_fused_cloud_peak_on_the_surface_and_use_only_nearby_cells(rng: np.random.Generator) -> None:
    import fusion

    cloud = FusedCloud(0.01)
    for _ in range(3):
        cloud.integrate(*noisy_plane(rng, 20_000, 0.001, size=0.4), viewpoint=[0, 0, 1])
    snap = cloud.snapshot()
    # a vertical slice across the plane: the likelihood peaks at z = 5 mm in every column away from the rim
    maps = fusion.cloud_maps_on_plane(
        snap, origin=[0, 0, PLANE_Z], normal=[0, 1, 0], extent=(0.2, 0.06), resolution=(61, 41), up=[0, 0, 1]
    )
    heights = maps.points[..., 2]
    peak = heights[np.argmax(maps.likelihood, axis=0), np.arange(heights.shape[1])]
    assert np.all(np.abs(peak - PLANE_Z) <= 0.0015)
    # restricting to nearby cells changes nothing: compare with the maps over every cell
    queries = maps.points.reshape(-1, 3)[::7]
    near_f, near_c = fusion.cloud_maps(snap, queries)
    all_f, all_c = fusion.evaluate_maps(fusion.snapshot_fits(snap), queries)
    assert np.allclose(near_f, all_f, rtol=1e-10, atol=1e-12) and np.allclose(near_c, all_c, rtol=1e-10, atol=1e-12)
    grid = fusion.cloud_maps_on_grid(snap, lower=[-0.05, -0.05, -0.01], upper=[0.05, 0.05, 0.02], resolution=(4, 4, 31))
    column = grid.points[1, 2, :, 2]
    assert abs(column[np.argmax(grid.likelihood[1, 2])] - PLANE_Z) <= 0.001


def test_the_confidence_summary_read_in_place_matches_a_snapshot(kitchen_frames: list) -> None:
    """What a live view polls without copying the cloud: the mean confidence and the share above a threshold of the
    cells refreshed last, and how many frames behind they are; against a snapshot's own arrays."""
    cloud = FusedCloud(0.01)
    assert cloud.confidence_summary(0.7) == (None, None, 0, 0)
    first, second = kitchen_frames[0], kitchen_frames[1]
    cloud.integrate(first.points, first.covariances, viewpoint=first.viewpoint)
    cloud.refresh()
    cloud.integrate(second.points, second.covariances, viewpoint=second.viewpoint)  # not refreshed yet
    live = cloud.snapshot(refresh=False)
    mean, share, counted, stale = cloud.confidence_summary(0.7)
    assert counted == len(live) < cloud.cells and stale == live.stale_frames == 1
    assert mean == pytest.approx(float(np.mean(live.confidence)), abs=1e-6)
    assert share == pytest.approx(float(np.mean(live.confidence >= 0.7)), abs=1e-12)
    assert 0.0 < share < 1.0


def test_refreshes_count_the_refreshes_that_finished(kitchen_frames: list) -> None:
    """What a live view goes by to know whether the statistics changed: one more for each refresh that took in
    something (a refreshing snapshot's included), none for one that found nothing to do or for fusion alone."""
    cloud = FusedCloud(0.01)
    first, second = kitchen_frames[0], kitchen_frames[1]
    assert cloud.refreshes == 0
    cloud.integrate(first.points, first.covariances, viewpoint=first.viewpoint)
    assert cloud.refreshes == 0 and cloud.refresh() > 0 and cloud.refreshes == 1
    assert cloud.refresh() == 0 and cloud.refreshes == 1  # nothing touched since
    cloud.snapshot(refresh=True)
    assert cloud.refreshes == 1
    cloud.integrate(second.points, second.covariances, viewpoint=second.viewpoint)
    assert cloud.refreshes == 1 and cloud.snapshot(refresh=False).stale_frames == 1
    assert cloud.snapshot(refresh=True).stale_frames == 0 and cloud.refreshes == 2


def test_the_surface_a_planner_reads_is_the_snapshots(kitchen_frames: list) -> None:
    """``surface`` copies the positions, normals and noise covariances a snapshot holds (the cells refreshed last
    while frames are pending), and nothing else; they follow the raw observations: each position is its cell's
    observations' mean."""
    cloud = FusedCloud(0.01, fidelity=False)
    first, second = kitchen_frames[0], kitchen_frames[1]
    cloud.integrate(first.points, first.covariances, viewpoint=first.viewpoint)
    cloud.refresh()
    cloud.integrate(second.points, second.covariances, viewpoint=second.viewpoint)  # not refreshed yet
    for refresh in (False, True):
        surface, snapshot = cloud.surface(refresh=refresh), cloud.snapshot(refresh=refresh)
        assert len(surface) == len(snapshot) and surface.voxel_size == snapshot.voxel_size
        for name in ("positions", "normals", "covariance6"):
            np.testing.assert_array_equal(getattr(surface, name), getattr(snapshot, name))
            assert not getattr(surface, name).flags.writeable
    assert len(cloud.surface(refresh=False)) == cloud.cells  # refreshed above: nothing pending
    points = np.vstack([first.points, second.points])
    cells = np.floor(points / 0.01).astype(np.int64)
    key = tuple(np.asarray(snapshot.voxels[0]))
    inside = np.all(cells == key, axis=1)
    np.testing.assert_allclose(surface.positions[0], points[inside].mean(axis=0), atol=1e-9)


def test_a_refreshing_snapshot_lets_integration_go_on_and_is_exact(kitchen_frames: list) -> None:
    """snapshot() refreshes on a copy first: a frame integrated while that refresh runs is in the snapshot, with
    statistics equal to those of a cloud that fused the same frames and was refreshed from scratch."""
    *first, last = kitchen_frames
    cloud, reference = FusedCloud(0.01), FusedCloud(0.01)
    for p in kitchen_frames:
        reference.integrate(p.points, p.covariances, viewpoint=p.viewpoint)
    for p in first:
        cloud.integrate(p.points, p.covariances, viewpoint=p.viewpoint)
    taken: list[CloudSnapshot] = []
    reader = threading.Thread(target=lambda: taken.append(cloud.snapshot()))
    reader.start()
    deadline = time.monotonic() + 30
    while not cloud._refresh_lock.locked():  # the reader's refresh has begun
        if time.monotonic() > deadline or not reader.is_alive():
            pytest.fail("the snapshot's refresh never began")
    cloud.integrate(last.points, last.covariances, viewpoint=last.viewpoint)  # would wait out the refresh before
    reader.join()
    [snap] = taken
    truth = reference.snapshot()
    assert snap.frames == len(kitchen_frames)  # the frame integrated during the refresh is in it
    assert np.array_equal(snap.keys, truth.keys)
    np.testing.assert_allclose(snap.variation, truth.variation, rtol=0, atol=1e-5)
    alignment = np.abs(np.sum(snap.normals * truth.normals, axis=1))  # a normal's side follows the refresh history
    assert alignment.min() > 1 - 1e-4


def test_the_confidence_estimate_is_the_statistic_of_the_cloud_as_it_is_now(kitchen_frames: list) -> None:
    """estimate_confidence computes sampled cells' lambda_i afresh from the current moments: with every block it is
    exactly what a refresh would say now, though the cloud's own statistics lag; a sample lands within its
    standard errors; nothing of the cloud changes."""
    cloud, reference = FusedCloud(0.01), FusedCloud(0.01)
    for p in kitchen_frames:
        reference.integrate(p.points, p.covariances, viewpoint=p.viewpoint)
    for k, p in enumerate(kitchen_frames):
        cloud.integrate(p.points, p.covariances, viewpoint=p.viewpoint)
        if k == 2:
            cloud.refresh()  # the last two frames are in no statistic of the cloud's
    reference.refresh()
    exact_mean, exact_share, exact_cells, _ = reference.confidence_summary(0.7)
    lagging_mean, _, lagging_cells, stale = cloud.confidence_summary(0.7)
    assert stale == 2 and lagging_cells < exact_cells and abs(lagging_mean - exact_mean) > 1e-3
    before = cloud._variation[: cloud.cells].copy()

    whole = cloud.estimate_confidence(0.7, blocks=10**9)
    assert whole is not None and whole.sampled_cells == whole.cells == exact_cells and whole.frames == 5
    assert whole.mean_confidence == pytest.approx(exact_mean, abs=1e-6) and whole.mean_confidence_se == 0
    assert whole.coverage == pytest.approx(exact_share, abs=1e-9) and whole.coverage_se == 0

    inside = 0
    for seed in range(20):
        sample = cloud.estimate_confidence(0.7, blocks=64, seed=seed)
        assert sample is not None and 0 < sample.sampled_cells < exact_cells
        assert 0 < sample.mean_confidence_se < 0.05 and 0 < sample.coverage_se < 0.1
        assert abs(sample.mean_confidence - exact_mean) < 4 * sample.mean_confidence_se
        inside += abs(sample.coverage - exact_share) < 2 * sample.coverage_se
    assert inside >= 14  # ~95 % of 2-sigma intervals hold the truth; 14 of 20 allows for estimated errors

    assert np.array_equal(cloud._variation[: cloud.cells], before) and cloud.stale_frames == 2
    assert FusedCloud(0.01).estimate_confidence(0.7) is None
    tiny = FusedCloud(0.01)  # one block, so every block is drawn: the exact values, no error
    tiny.integrate(np.array([[0.001, 0.001, 0.001], [0.011, 0.001, 0.002]]), np.tile(np.eye(3) * 1e-6, (2, 1, 1)))
    one = tiny.estimate_confidence(0.7)
    tiny.refresh()
    assert one is not None and one.sampled_cells == 2 and one.mean_confidence_se == one.coverage_se == 0
    assert one.mean_confidence == pytest.approx(tiny.confidence_summary(0.7)[0], abs=1e-6)
    with pytest.raises(ValueError, match="threshold"):
        cloud.estimate_confidence(float("nan"))
    with pytest.raises(ValueError, match="blocks"):
        cloud.estimate_confidence(0.7, blocks=1)
