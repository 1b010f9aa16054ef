"""Live fidelity (Sec. 6.2): a frame's own local fit, and DepthAI's confidence map, weight its observations."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest

from fusion import CloudSnapshot
from ingest import DepthFrame, StereoNoise, frame_to_points, open_source
from ingest.backprojection import pixel_rays
from ingest.sample_data import DEFAULT_RECORDING, sample_path
from service.pipeline import FIT_RADIUS_PX, ScanSession

pytestmark = pytest.mark.timeout(120)

K = np.array([[400.0, 0, 159.5], [0, 400.0, 119.5], [0, 0, 1]])
NORMAL = np.array([0.2, -0.1, 1.0]) / np.linalg.norm([0.2, -0.1, 1.0])
OFFSET = 1.5  # the plane NORMAL . p = OFFSET, 1.5 m in front of the camera
NOISE = StereoNoise(baseline_m=0.075, sigma_disparity_px=0.1)
NO_FIT = {"fit_radius_px": None}  # the points carry no confidence: fidelity from the noise alone


def plane_frame(rng: np.random.Generator, *, noise_m: float, seq: int, shift_m: float = 0.0) -> DepthFrame:
    """A 320x240 depth frame of the plane, depth noise ``noise_m``; ``shift_m`` moves the whole frame along
    the optical axis (a misregistered frame). The noise model reports the same sigmas for every frame."""
    x, y = pixel_rays(height=240, width=320, K=K)
    depth = OFFSET / (NORMAL[0] * x + NORMAL[1] * y + NORMAL[2]) + shift_m
    depth = depth + noise_m * rng.standard_normal(depth.shape)
    return DepthFrame(
        depth=depth.astype(np.float32), K=K, pose=np.eye(4), timestamp=seq * 0.1, seq=seq, sensor_id="p", noise=NOISE
    )


def fidelity_gain(session: ScanSession, frame: DepthFrame) -> tuple[float, CloudSnapshot, CloudSnapshot]:
    """W that fusing ``frame`` added to the cloud (the sum of its observations' weights), and the snapshots
    before and after."""
    before = session.snapshot()
    assert session.add_frame(frame).accepted
    after = session.snapshot()
    return float(after.fidelity.sum() - before.fidelity.sum()), before, after


def plane_error(snapshot: CloudSnapshot, keys: np.ndarray) -> float:
    """RMS distance of the fused means of the cells ``keys`` from the true plane (m)."""
    rows = np.searchsorted(snapshot.keys, keys, sorter=np.argsort(snapshot.keys))
    rows = np.argsort(snapshot.keys)[rows]
    assert np.array_equal(snapshot.keys[rows], keys)
    return float(np.sqrt(np.mean((snapshot.positions[rows] @ NORMAL - OFFSET) ** 2)))


@pytest.mark.parametrize("extra_noise_m", [0.004, 0.008])
def test_a_noisy_frame_gets_less_weight_and_moves_the_surface_less(extra_noise_m: float) -> None:
    clean = [plane_frame(np.random.default_rng(i), noise_m=0.0005, seq=i) for i in range(5)]
    noisy = plane_frame(np.random.default_rng(99), noise_m=extra_noise_m, seq=5)
    gains, errors = {}, {}
    for name, options in (("confidence", {}), ("noise only", NO_FIT)):
        session = ScanSession(voxel_size=0.01, points_options=options)
        for frame in clean[:4]:
            session.add_frame(frame)
        twin = ScanSession(voxel_size=0.01, points_options=options)
        for frame in clean[:4]:
            twin.add_frame(frame)
        gain_clean, _, _ = fidelity_gain(twin, clean[4])
        gain_noisy, before, after = fidelity_gain(session, noisy)
        gains[name] = gain_noisy / gain_clean
        errors[name] = (plane_error(before, before.keys), plane_error(after, before.keys))
    # the noise model reports the same sigmas for both frames: without confidence both weigh the same
    assert gains["noise only"] == pytest.approx(1.0, abs=0.02)
    assert gains["confidence"] < 0.6
    # the same four clean frames, then the noisy one: it drags the cells seen before away from the plane,
    # less with confidence
    assert errors["confidence"][0] == pytest.approx(errors["noise only"][0], rel=0.05)
    moved = {name: after - before for name, (before, after) in errors.items()}
    assert moved["noise only"] > 1e-4
    assert moved["confidence"] < 0.7 * moved["noise only"]


def test_the_fused_mean_is_the_confidence_weighted_mean_of_the_raw_observations() -> None:
    """The best-observed cell's fused position and W against the observations that fell in it, weighted by
    hand: confidence times (1 mm)^2 / (tr Omega / 3), Sec. 6.2 as fusion.FusedCloud documents it."""
    frames = [plane_frame(np.random.default_rng(i), noise_m=0.0005, seq=i) for i in range(3)]
    frames.append(plane_frame(np.random.default_rng(7), noise_m=0.008, seq=3))
    session = ScanSession(voxel_size=0.01)
    for frame in frames:
        assert session.add_frame(frame).accepted
    snapshot = session.snapshot()
    cell = int(np.argmax(snapshot.count))
    voxel = np.floor(snapshot.positions[cell] / 0.01)  # a mean of points in a cell lies in the cell
    inside, weights = [], []
    for frame in frames:
        points = frame_to_points(frame, fit_radius_px=FIT_RADIUS_PX)
        assert points.confidence is not None
        mask = (np.floor(points.points / 0.01) == voxel).all(axis=1)
        variance = np.trace(points.covariances[mask], axis1=1, axis2=2) / 3
        inside.append(points.points[mask])
        weights.append(points.confidence[mask] * 1e-6 / variance)
    w = np.concatenate(weights)
    assert len(w) == snapshot.count[cell]
    assert np.allclose(snapshot.positions[cell], np.average(np.concatenate(inside), axis=0, weights=w), atol=1e-9)
    assert snapshot.fidelity[cell] == pytest.approx(w.sum(), rel=1e-6)
    assert w[-len(weights[-1]) :].mean() < 0.6 * w[: len(weights[0])].mean()  # the noisy frame's share is small


def test_a_rigidly_offset_frame_looks_clean_to_its_own_fit() -> None:
    """A frame 3 mm out of register is as flat as a registered one: its own fit cannot see the offset (the
    fused cloud's cell statistics must), so it weighs as much as a clean frame."""
    clean = [plane_frame(np.random.default_rng(i), noise_m=0.0005, seq=i) for i in range(5)]
    shifted = plane_frame(np.random.default_rng(98), noise_m=0.0005, seq=5, shift_m=0.003)
    session, twin = ScanSession(voxel_size=0.01), ScanSession(voxel_size=0.01)
    for frame in clean[:4]:
        session.add_frame(frame)
        twin.add_frame(frame)
    gain_clean, _, _ = fidelity_gain(twin, clean[4])
    gain_shifted, _, _ = fidelity_gain(session, shifted)
    assert gain_shifted / gain_clean == pytest.approx(1.0, abs=0.03)


@pytest.fixture(scope="module")
def kitchen() -> list[DepthFrame]:
    frames = itertools.islice(open_source("recording", path=sample_path(DEFAULT_RECORDING)), 4)
    return [frame for frame in frames if isinstance(frame, DepthFrame)]


def test_a_real_frame_with_extra_noise_weighs_less(kitchen: list[DepthFrame]) -> None:
    """Three real frames, then the fourth as recorded or with 4 mm of extra depth noise on every pixel."""
    rng = np.random.default_rng(5)
    last = kitchen[3]
    valid = last.depth > 0
    depth = last.depth.astype(np.float64)
    depth[valid] += 0.004 * rng.standard_normal(int(valid.sum()))
    noisy = dataclasses.replace(last, depth=depth.astype(np.float32))
    ratios = {}
    for name, options in (("confidence", {"stride": 2}), ("noise only", {"stride": 2, **NO_FIT})):
        gains = []
        for frame in (last, noisy):
            session = ScanSession(voxel_size=0.01, points_options=options)
            for earlier in kitchen[:3]:
                session.add_frame(earlier)
            gains.append(fidelity_gain(session, frame)[0])
        ratios[name] = gains[1] / gains[0]
    # the structured-light model already widens the sigmas where the noise tilts the central differences
    assert 0.85 < ratios["noise only"] <= 1.0
    assert ratios["confidence"] < 0.85 * ratios["noise only"], ratios


def test_low_confidence_pixels_of_the_depthai_map_weigh_less() -> None:
    """The left half of the frame at DepthAI confidence 64, the right half at 255: the left half's
    observations weigh 64/255 of what they weigh without a map, the right half's as much."""
    frame = plane_frame(np.random.default_rng(3), noise_m=0.0005, seq=0)
    confidence = np.full(frame.depth.shape, 255, dtype=np.uint8)
    confidence[:, :160] = 64
    mapped = dataclasses.replace(frame, confidence=confidence)
    halves = {}
    for name, source in (("map", mapped), ("no map", frame)):
        session = ScanSession(voxel_size=0.01)
        session.add_frame(source)
        snapshot = session.snapshot()
        u = snapshot.positions @ K[0] / (snapshot.positions @ K[2])  # image column of each cell's mean
        inner = (u < 150) | (u > 170)  # cells wholly on one side (a 1 cm cell spans ~3 columns here)
        halves[name] = (snapshot.fidelity[inner & (u < 160)].sum(), snapshot.fidelity[inner & (u > 160)].sum())
    assert halves["map"][0] / halves["no map"][0] == pytest.approx(64 / 255, rel=1e-6)
    assert halves["map"][1] / halves["no map"][1] == pytest.approx(1.0, rel=1e-6)


def test_without_fidelity_weights_no_fit_is_computed() -> None:
    session = ScanSession(voxel_size=0.01, fidelity=False)
    assert session.points_options["fit_radius_px"] is None
    assert ScanSession(voxel_size=0.01).points_options["fit_radius_px"] == FIT_RADIUS_PX
