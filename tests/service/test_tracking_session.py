"""A session tracking a camera without poses: against recorded and synthetic truth, a jump and a plane end in
``lost`` with nothing wrong fused, a loss is relocalised and confirmed before fusing resumes."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fusion.poses import rigid_inverse
from ingest import DepthFrame, open_source
from ingest.sources.synthetic import SyntheticSource
from service.pipeline import LOST, RELOCALIZING, TRACKING, ScanSession

pytestmark = pytest.mark.timeout(600)

SEVEN_SCENES = "../shared/data/7scenes-redkitchen-subset"
ORBIT = 720  # synthetic frames 0.5 degrees (about 0.7 cm) apart round the orbit


def synthetic(scene: str) -> SyntheticSource:
    frames = open_source("synthetic", scene=scene, frames=ORBIT, width=640, height=480, focal_px=520.0, seed=2)
    assert isinstance(frames, SyntheticSource)
    return frames


def stream(frames: list[DepthFrame]) -> list[DepthFrame]:
    """The frames as a camera without poses would send them: numbered and timed at 30 frames/s, in this order."""
    return [dataclasses.replace(f, pose=None, seq=k, timestamp=k / 30) for k, f in enumerate(frames)]


def relative_error(session: ScanSession, truth: dict[int, np.ndarray]) -> dict[int, float]:
    """seq -> distance (m) of each fused frame's pose from its true pose, both relative to the first frame."""
    origin = rigid_inverse(truth[min(session.tracked_poses)])
    return {
        seq: float(np.linalg.norm(pose[:3, 3] - (origin @ truth[seq])[:3, 3]))
        for seq, pose in session.tracked_poses.items()
    }


@pytest.mark.skipif(not __import__("pathlib").Path(SEVEN_SCENES).is_dir(), reason="needs ../shared/data")
def test_7_scenes_at_30_hz_without_poses_stay_within_a_centimetre_of_the_recorded_poses() -> None:
    frames = [f for f in open_source("dataset", path=SEVEN_SCENES) if f.seq <= 20]
    assert len(frames) == 21
    session = ScanSession(voxel_size=0.01, points_options={"stride": 2})
    outcomes = [session.add_frame(dataclasses.replace(f, pose=None)) for f in frames]
    assert all(o.accepted for o in outcomes), [o.reason for o in outcomes if not o.accepted]
    assert session.tracking == TRACKING and [o.tracking for o in outcomes] == [TRACKING] * 21
    errors = relative_error(session, {f.seq: f.pose for f in frames})  # type: ignore[misc]
    rms = float(np.sqrt(np.mean(np.square(list(errors.values())))))
    assert rms < 0.01 and max(errors.values()) < 0.015, errors
    # each tracked frame reports its pose's uncertainty, far below what tracking reached
    sigmas = [o.pose_sigma_m for o in outcomes[1:]]
    assert all(s is not None and 0 < s < 0.005 for s in sigmas), sigmas


def test_a_sudden_jump_is_never_fused_and_the_session_ends_lost() -> None:
    box = synthetic("box")
    smooth = [box.frame(seq) for seq in range(84, 96)]
    jumped = [box.frame(seq) for seq in range(300, 304)]  # 108 degrees further round the orbit, in one frame
    frames = stream(smooth + jumped)
    session = ScanSession(voxel_size=0.01, points_options={"stride": 2})
    outcomes = [session.add_frame(f) for f in frames[: len(smooth)]]
    cells, observations = session.cloud.cells, session.cloud.frames
    outcomes += [session.add_frame(f) for f in frames[len(smooth) :]]
    assert [o.accepted for o in outcomes] == [True] * len(smooth) + [False] * len(jumped)
    assert session.tracking == LOST and outcomes[len(smooth)].tracking == LOST
    assert session.cloud.cells == cells and session.cloud.frames == observations  # nothing of the jump fused
    truth = {k: f.pose for k, f in enumerate(smooth + jumped)}
    errors = relative_error(session, truth)  # type: ignore[arg-type]
    assert set(errors) == set(range(len(smooth))) and max(errors.values()) < 0.005, errors


def test_a_featureless_plane_ends_lost_with_nothing_fused_after_the_first_frame() -> None:
    plane = synthetic("plane")
    session = ScanSession(voxel_size=0.01, points_options={"stride": 2})
    outcomes = [session.add_frame(f) for f in stream([plane.frame(seq) for seq in range(0, 8)])]
    assert [o.accepted for o in outcomes] == [True] + [False] * 7
    assert all("degenerate geometry" in o.reason for o in outcomes[1:]), [o.reason for o in outcomes]
    assert session.tracking == LOST and session.cloud.frames == 1


def test_after_a_loss_tracking_resumes_only_when_the_next_frame_confirms_the_relocalised_pose() -> None:
    box = synthetic("box")
    before = [box.frame(seq) for seq in range(84, 92)]
    away = [box.frame(300)]  # the camera is covered or pointed elsewhere for a frame
    after = [box.frame(seq) for seq in range(94, 98)]
    frames = stream(before + away + after)
    session = ScanSession(voxel_size=0.01, points_options={"stride": 2})
    states = []
    for frame in frames:
        outcome = session.add_frame(frame)
        states.append((outcome.accepted, outcome.tracking))
    assert states == (
        [(True, TRACKING)] * len(before)
        + [(False, LOST)]  # the frame away fails
        + [(False, RELOCALIZING)]  # the next is relocalised against the model, not fused yet
        + [(True, TRACKING)] * (len(after) - 1)  # confirmed by the one after: fused again
    )
    truth = {k: f.pose for k, f in enumerate(before + away + after)}
    errors = relative_error(session, truth)  # type: ignore[arg-type]
    resumed = [k for k in errors if k > len(before)]
    assert resumed == list(range(len(before) + 2, len(frames))) and max(errors.values()) < 0.005, errors


def test_tracking_bounds_are_settings_and_an_unknown_one_is_refused() -> None:
    session = ScanSession(tracking_options={"min_inlier_ratio": 0.9})
    assert session.tracking_bounds.min_inlier_ratio == 0.9
    with pytest.raises(TypeError, match="min_inliers"):
        ScanSession(tracking_options={"min_inliers": 0.9})


def test_a_gyroscope_gives_the_rotation_prior_when_the_camera_turns_faster() -> None:
    """The box orbited at 0.5 degrees a frame, then at 3: the constant-velocity prior is 2.5 degrees off at the
    change; the gyroscope's rates (true rates about the camera's axes, held over each interval) put the prior's
    rotation on the truth, and both sessions fuse every frame where it belongs."""
    from scipy.spatial.transform import Rotation

    from ingest.imu import GyroSamples

    box = synthetic("box")
    seqs = [84, 85, 86, 87, 88, 94, 100, 106]  # 0.5, then 3 degrees a frame
    frames = stream([box.frame(seq) for seq in seqs])
    truth = [box.poses[seq] for seq in seqs]
    with_gyro = []
    for k, frame in enumerate(frames):
        if k == 0:
            with_gyro.append(frame)
            continue
        turn = Rotation.from_matrix(truth[k - 1][:3, :3].T @ truth[k][:3, :3]).as_rotvec()  # camera axes
        start, end = frames[k - 1].timestamp, frame.timestamp
        times = start + (end - start) * np.arange(6) / 6  # 180 Hz, a sample at each frame's time
        gyro = GyroSamples(times, np.tile(turn / (end - start), (6, 1)))
        with_gyro.append(dataclasses.replace(frame, gyro=gyro))
    plain, gyro_session = ScanSession(points_options={"stride": 2}), ScanSession(points_options={"stride": 2})
    plain_out = [plain.add_frame(f) for f in frames]
    gyro_out = [gyro_session.add_frame(f) for f in with_gyro]
    assert all(o.accepted for o in plain_out + gyro_out), [o.reason for o in plain_out + gyro_out]
    change = seqs.index(94)
    assert plain_out[change].prior_deviation_deg > 2.0  # type: ignore[operator]
    assert all(o.prior_deviation_deg < 0.1 for o in gyro_out[1:]), [o.prior_deviation_deg for o in gyro_out]  # type: ignore[operator]
    for session in (plain, gyro_session):
        errors = relative_error(session, dict(enumerate(truth)))
        assert max(errors.values()) < 0.005, errors


def test_a_camera_back_beyond_reach_of_the_last_pose_is_found_by_global_registration() -> None:
    """Lost for over a second, the camera comes back 25 degrees further round the box: tracking from the last
    good pose cannot reach it; the global registration (FPFH + RANSAC) gives the guess that tracking verifies."""
    from fusion.tracking import track_depth
    from ingest.noise import depth_sigmas

    box = synthetic("box")
    before = [box.frame(seq) for seq in range(80, 92, 2)]
    back = [box.frame(seq) for seq in (142, 143, 144, 145)]
    frames = stream(before) + [
        dataclasses.replace(f, pose=None, seq=len(before) + k, timestamp=2.0 + k / 30) for k, f in enumerate(back)
    ]
    session = ScanSession(voxel_size=0.01, points_options={"stride": 2})
    outcomes = [session.add_frame(f) for f in frames[: len(before)]]
    session.tracking = LOST  # as after a frame that failed (the camera covered); nothing else changes
    positions, weights = session.cloud.cell_means()
    from_last = track_depth(
        back[0].depth,
        K=back[0].K,
        sigma_m=depth_sigmas(back[0].noise, depth=back[0].depth, focal_px=520.0),
        model_positions=positions,
        model_weights=weights,
        voxel_size=0.01,
        predicted_pose=session._pose,  # type: ignore[arg-type]
        previous_pose=session._pose,  # type: ignore[arg-type]
        dt_s=1.9,
    )
    truth_back = rigid_inverse(before[0].pose) @ back[0].pose  # type: ignore[operator]
    assert not from_last.accepted or np.linalg.norm(from_last.pose[:3, 3] - truth_back[:3, 3]) > 0.05
    outcomes += [session.add_frame(f) for f in frames[len(before) :]]
    assert [o.tracking for o in outcomes[len(before) :]] == [RELOCALIZING, TRACKING, TRACKING, TRACKING]
    truth = {k: f.pose for k, f in enumerate(before + back)}
    errors = relative_error(session, truth)  # type: ignore[arg-type]
    assert sorted(errors) == [*range(len(before)), len(before) + 1, len(before) + 2, len(before) + 3]
    assert max(errors.values()) < 0.005, errors


def test_a_session_that_does_not_record_poses_keeps_none_and_tracks_the_same() -> None:
    box = synthetic("box")
    frames = stream([box.frame(seq) for seq in range(84, 90)])
    kept, unkept = (
        ScanSession(points_options={"stride": 2}),
        ScanSession(points_options={"stride": 2}, record_poses=False),
    )
    for frame in frames:
        assert kept.add_frame(frame).accepted and unkept.add_frame(frame).accepted
    assert len(kept.tracked_poses) == len(frames) and unkept.tracked_poses == {}
    np.testing.assert_array_equal(kept._pose, unkept._pose)  # type: ignore[arg-type]
