"""Recordings: DepthAI's RecordMessage/ReplayMessage interoperate with our reader and writer; damage is reported."""

from __future__ import annotations

import datetime
import itertools
import logging
import shutil
import struct
import tarfile
import time
from pathlib import Path

import depthai as dai
import numpy as np
import pytest

from ingest import CalibrationError, RecordingError, StereoNoise, StructuredLightNoise, open_source
from ingest.depthai_io import calibration_for_intrinsics, make_imgframe
from ingest.images import depth_units_to_metres
from ingest.recording import CALIBRATION, DEPTH_STREAM, MANIFEST, POSES, Manifest, write_recording
from tests.utils.recordings import K, frame_from_raw, raw_frames, record_with_depthai, stereo_calibration

pytestmark = pytest.mark.timeout(60)


def test_recordmessage_recording_reads_back_identically(tmp_path: Path, rng: np.random.Generator) -> None:
    raws = raw_frames(6, rng)
    stamps = [12.5 + i / 30 + 1e-6 * i for i in range(6)]
    messages = [
        make_imgframe(raw, K=K, timestamp=t, seq=100 + i, socket=dai.CameraBoardSocket.CAM_C)
        for i, (raw, t) in enumerate(zip(raws, stamps, strict=True))
    ]
    sent_stamps = [m.getTimestamp().total_seconds() for m in messages]
    folder = record_with_depthai(tmp_path / "oak", messages, stereo_calibration())

    frames = list(open_source("recording", path=folder))
    assert [f.seq for f in frames] == list(range(100, 106))
    assert [f.timestamp for f in frames] == pytest.approx(sent_stamps, abs=1e-9)
    for frame, raw in zip(frames, raws, strict=True):
        assert np.array_equal(frame.depth, depth_units_to_metres(raw, metres_per_unit=0.001))
        assert np.array_equal(frame.K, K)
        assert frame.pose is None
    # no manifest: an OAK recording, stereo noise from the *calibrated* 7.4 cm baseline, not the 7.5 cm design
    noise = frames[0].noise
    assert isinstance(noise, StereoNoise)
    assert noise.baseline_m == pytest.approx(0.074, rel=1e-6)


def test_written_recordings_replay_through_depthais_replaymessage(tmp_path: Path, rng: np.random.Generator) -> None:
    raws = raw_frames(5, rng, (120, 160))
    k_small = np.array([[150.0, 0, 80], [0, 150.0, 60], [0, 0, 1]])
    frames = [frame_from_raw(raw, seq=i, timestamp=3.0 + i / 15, k=k_small) for i, raw in enumerate(raws)]
    calib = calibration_for_intrinsics(K=k_small, width=160, height=120, board="test")
    written = write_recording(frames, tmp_path / "rec", calibration=calib, manifest=Manifest(sensor_id="s"))
    assert written == 5

    replayed = []
    with dai.Pipeline(False) as pipeline:
        replay = pipeline.create(dai.node.ReplayMessage)
        replay.setReplayFile(str(tmp_path / "rec" / DEPTH_STREAM))
        replay.setFps(200.0)
        replay.setLoop(False)
        queue = replay.out.createOutputQueue(maxSize=16, blocking=True)
        pipeline.start()
        deadline = time.monotonic() + 20
        while len(replayed) < 5 and time.monotonic() < deadline:
            message = queue.get(datetime.timedelta(milliseconds=100))
            if message is not None:
                replayed.append(message)
    assert [m.getSequenceNum() for m in replayed] == list(range(5))
    for message, raw in zip(replayed, raws, strict=True):
        assert np.array_equal(message.getFrame(), raw)
        assert np.allclose(message.getTransformation().getIntrinsicMatrix(), k_small)


def test_packed_recordings_and_poses_round_trip(tmp_path: Path, rng: np.random.Generator) -> None:
    poses = []
    for i in range(4):
        pose = np.eye(4)
        angle = 0.1 * i
        pose[:3, :3] = [[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]]
        pose[:3, 3] = [0.1 * i, -0.2, 1.0]
        poses.append(pose)
    frames = [
        frame_from_raw(raw, seq=i, timestamp=i / 30, pose=pose)
        for i, (raw, pose) in enumerate(zip(raw_frames(4, rng), poses, strict=True))
    ]
    calib = calibration_for_intrinsics(K=K, width=640, height=400, board="x")
    manifest = Manifest(sensor_id="x", noise=StructuredLightNoise().to_dict())
    write_recording(frames, tmp_path / "rec.tar", calibration=calib, manifest=manifest)
    with tarfile.open(tmp_path / "rec.tar") as tar:
        assert sorted(tar.getnames()) == sorted([CALIBRATION, DEPTH_STREAM, MANIFEST, POSES])
    back = list(open_source("recording", path=tmp_path / "rec.tar"))
    assert len(back) == 4
    for a, b in zip(frames, back, strict=True):
        assert np.array_equal(a.depth, b.depth)
        assert b.pose is not None and np.allclose(a.pose, b.pose, atol=1e-8)  # type: ignore[arg-type]
        assert b.noise == StructuredLightNoise()
    with pytest.raises(RecordingError, match="already exists"):
        write_recording(frames, tmp_path / "rec.tar", calibration=calib, manifest=manifest)


def test_poses_pair_with_frames_by_order_when_every_timestamp_is_the_same(
    tmp_path: Path, rng: np.random.Generator
) -> None:
    """Issue 15, item 13: frames pushed without a timestamp to an older server were all stamped 0.0, and the reader
    gave every frame the first pose (nearest in time). With repeated stamps the k-th pose is the k-th frame's."""
    poses = [np.eye(4) for _ in range(3)]
    for i, pose in enumerate(poses):
        pose[:3, 3] = [0.25 * i, 0.0, 1.0]  # written out: frame i sits 25 cm further along x
    frames = [frame_from_raw(raw, seq=i, timestamp=0.0, pose=pose) for i, (raw, pose) in enumerate(zip(
        raw_frames(3, rng), poses, strict=True))]  # fmt: skip
    calib = calibration_for_intrinsics(K=K, width=640, height=400, board="x")
    manifest = Manifest(sensor_id="x", noise=StructuredLightNoise().to_dict())
    write_recording(frames, tmp_path / "rec", calibration=calib, manifest=manifest)
    back = list(open_source("recording", path=tmp_path / "rec"))
    assert [b.pose[0, 3] for b in back if b.pose is not None] == [0.0, 0.25, 0.5]
    assert [np.array_equal(a.depth, b.depth) for a, b in zip(frames, back, strict=True)] == [True] * 3

    lines = (tmp_path / "rec" / POSES).read_text().splitlines()
    (tmp_path / "rec" / POSES).write_text("\n".join([*lines, lines[-1]]) + "\n")  # one pose too many
    with pytest.raises(RecordingError, match="repeated timestamps and 4 poses for 3 frames"):
        open_source("recording", path=tmp_path / "rec")


def test_replay_at_recorded_rate_and_looping(tmp_path: Path, rng: np.random.Generator) -> None:
    frames = [frame_from_raw(raw, seq=i, timestamp=i / 10) for i, raw in enumerate(raw_frames(4, rng))]
    calib = calibration_for_intrinsics(K=K, width=640, height=400, board="x")
    write_recording(
        frames, tmp_path / "rec", calibration=calib, manifest=Manifest(noise=StructuredLightNoise().to_dict())
    )
    start = time.monotonic()
    assert len(list(open_source("recording", path=tmp_path / "rec", realtime=True))) == 4
    assert time.monotonic() - start >= 0.3  # 4 frames at 10 fps span 0.3 s
    looped = list(itertools.islice(open_source("recording", path=tmp_path / "rec", loop=True), 10))
    assert [f.seq for f in looped] == [0, 1, 2, 3, 0, 1, 2, 3, 0, 1]


@pytest.fixture
def good_recording(tmp_path: Path, rng: np.random.Generator) -> Path:
    messages = [
        make_imgframe(raw, K=K, timestamp=i / 30, seq=i, socket=dai.CameraBoardSocket.CAM_C)
        for i, raw in enumerate(raw_frames(8, rng))
    ]
    return record_with_depthai(tmp_path / "good", messages, stereo_calibration())


def copy_recording(source: Path, target: Path) -> Path:
    shutil.copytree(source, target)
    return target


def _record_ends(data: bytes) -> list[int]:
    """Where each top-level record of an MCAP ends (walked by the records' lengths)."""
    ends, offset = [], 8
    while offset + 9 <= len(data):
        offset += 9 + struct.unpack_from("<Q", data, offset + 1)[0]
        ends.append(offset)
    return ends


def test_a_truncated_mcap_ends_at_its_last_whole_record_with_a_warning(
    good_recording: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """Issue 15, item 14: a file cut inside a record (a writer killed mid-write; no footer) raised after its last
    frame; now it ends there, every whole frame read, and a warning says how many bytes were left out."""
    damaged = copy_recording(good_recording, tmp_path / "cut")
    data = (damaged / DEPTH_STREAM).read_bytes()
    cut = len(data) // 2
    (damaged / DEPTH_STREAM).write_bytes(data[:cut])
    last_whole = max(end for end in _record_ends(data) if end <= cut)
    with caplog.at_level(logging.WARNING, logger="scanfuse.recording"):
        seen = [frame.seq for frame in open_source("recording", path=damaged)]
    assert 1 <= len(seen) < 8 and seen == list(range(len(seen)))
    assert f"{cut - last_whole} bytes after its last whole record left out, {len(seen)} frames read" in caplog.text


@pytest.mark.parametrize("where", ["header", "middle"])
def test_corrupt_mcap_is_reported(good_recording: Path, tmp_path: Path, where: str) -> None:
    damaged = copy_recording(good_recording, tmp_path / "bad")
    data = bytearray((damaged / DEPTH_STREAM).read_bytes())
    start = 0 if where == "header" else len(data) // 3
    data[start : start + 64] = bytes(range(64))
    (damaged / DEPTH_STREAM).write_bytes(bytes(data))
    with pytest.raises(RecordingError, match="corrupt or truncated MCAP"):
        list(open_source("recording", path=damaged))


def test_wrong_pixel_type_is_rejected(tmp_path: Path) -> None:
    frame = dai.ImgFrame()
    frame.setCvFrame(np.zeros((400, 640), np.uint8), dai.ImgFrame.Type.RAW8)
    frame.setSequenceNum(0)
    transformation = dai.ImgTransformation(640, 400, K.tolist())
    transformation.setExtrinsics(dai.Extrinsics(np.eye(3).tolist(), dai.Point3f(0, 0, 0), dai.CameraBoardSocket.CAM_C))
    frame.setTransformation(transformation)
    folder = record_with_depthai(tmp_path / "raw8", [frame], stereo_calibration())
    with pytest.raises(RecordingError, match="pixel type is RAW8, expected RAW16"):
        list(open_source("recording", path=folder))


def test_intrinsics_for_another_size_are_rejected(tmp_path: Path, rng: np.random.Generator) -> None:
    raw = raw_frames(1, rng)[0]
    frame = make_imgframe(raw, K=K, timestamp=0.0, seq=0, socket=dai.CameraBoardSocket.CAM_C)
    frame.setTransformation(dai.ImgTransformation(1280, 800, (K * [[2], [2], [1]]).tolist()))
    folder = record_with_depthai(tmp_path / "size", [frame], stereo_calibration())
    with pytest.raises(RecordingError, match="intrinsics are for 1280x800 but the depth image is 640x400"):
        list(open_source("recording", path=folder))


def test_missing_and_malformed_calibration(good_recording: Path, tmp_path: Path) -> None:
    missing = copy_recording(good_recording, tmp_path / "nocal")
    (missing / CALIBRATION).unlink()
    with pytest.raises(CalibrationError, match=r"has no calibration\.json"):
        open_source("recording", path=missing)
    broken = copy_recording(good_recording, tmp_path / "badcal")
    (broken / CALIBRATION).write_text('{"cameraData": [[1, {"intrinsicMatrix": ')
    with pytest.raises(CalibrationError, match="not valid JSON"):
        open_source("recording", path=broken)
    (broken / CALIBRATION).write_text('{"batchName": ""}')
    with pytest.raises(CalibrationError, match="no 'cameraData'"):
        open_source("recording", path=broken)
    mono = copy_recording(good_recording, tmp_path / "mono")
    calibration_for_intrinsics(K=K, width=640, height=400, board="mono").eepromToJsonFile(str(mono / CALIBRATION))
    with pytest.raises(CalibrationError, match="baseline"):
        open_source("recording", path=mono)  # stereo noise needs a stereo pair


def test_pose_files_that_do_not_cover_the_frames(good_recording: Path, tmp_path: Path) -> None:
    short = copy_recording(good_recording, tmp_path / "short")
    lines = [f"{i / 30:.6f} 0 0 0 0 0 0 1" for i in range(5)]
    (short / POSES).write_text("\n".join(lines) + "\n")
    with pytest.raises(RecordingError, match="5 poses for 8 frames"):
        open_source("recording", path=short)
    (short / POSES).write_text("\n".join([*lines, "0.2 0 0 0 0 0 0 1", "0.23 0 0 zero 0 0 0 1"]) + "\n")
    with pytest.raises(RecordingError, match=r"poses.txt, line 7: not a number in '0.23 0 0 zero 0 0 0 1'"):
        open_source("recording", path=short)


def test_not_a_recording(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match="no such recording"):
        open_source("recording", path=tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(RecordingError, match=r"no depth\.mcap"):
        open_source("recording", path=tmp_path / "empty")
    (tmp_path / "junk.tar").write_bytes(b"not a tar at all" * 100)
    with pytest.raises(RecordingError, match=r"not a recording folder and not a readable \.tar"):
        open_source("recording", path=tmp_path / "junk.tar")


def test_real_oak_calibration_gives_the_calibrated_baseline(shared_data: Path, tmp_path: Path) -> None:
    from ingest.depthai_io import load_calibration, stereo_noise_from_calibration

    path = shared_data / "oak-d-calibration" / "luxonis-depthai-python-example-calib.json"
    noise = stereo_noise_from_calibration(load_calibration(path), subpixel=True, fractional_bits=5)
    assert noise.baseline_m == pytest.approx(0.073789, rel=1e-4)  # the design value would be 0.075
