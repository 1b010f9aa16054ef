"""scanfuse export: the MCAP file read back with the mcap reader, decoded with mcap_protobuf and checked against
the source's own bytes (the recording's ImgFrames and poses.txt, the frames pushed to a real server) and
against a fusion of the same frames."""

from __future__ import annotations

import dataclasses
import shutil
import tarfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from fusion import CloudSnapshot, low_confidence_regions
from ingest import open_source
from ingest.sample_data import DEFAULT_RECORDING, sample_path
from service.export import export_foxglove
from service.pipeline import ScanSession
from tests.utils.server import ALPHA, as_the_server_sees_it, call, frame_query, png16, running_server

pytestmark = pytest.mark.timeout(300)

VOXEL_M = 0.05
STRIDE = 2  # SCANFUSE_INGEST__STRIDE for the exports: every 2nd pixel row and column becomes a point
POINTS_OPTIONS = {"stride": STRIDE, "min_depth_m": 0.1, "max_depth_m": 8.0}  # the settings' defaults otherwise
SCHEMAS = {
    "/camera/depth": "foxglove.RawImage",
    "/camera/calibration": "foxglove.CameraCalibration",
    "/tf": "foxglove.FrameTransform",
    "/fused/cloud": "foxglove.PointCloud",
    "/fused/regions": "foxglove.SceneUpdate",
}
KINECT_K = [585.0, 0, 320, 0, 585, 240, 0, 0, 1]  # 7-Scenes' published Kinect depth intrinsics
SATURATED = 65535


@dataclasses.dataclass
class Exported:
    summary: dict[str, Any]
    messages: dict[str, list[tuple[int, Any]]]  # topic -> (log time ns, decoded message), in file order
    progress: list[tuple[int, int | None]]


def export(source: Path, out: Path) -> Exported:
    calls: list[tuple[int, int | None]] = []
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("SCANFUSE_INGEST__STRIDE", str(STRIDE))
        summary = export_foxglove(
            source, out, voxel_size_m=VOXEL_M, progress=lambda done, total: calls.append((done, total))
        )
    return Exported(summary, read_back(out), calls)


def read_back(path: Path) -> dict[str, list[tuple[int, Any]]]:
    """Every message of an MCAP file, decoded; asserts each topic's schema and its protobuf encoding."""
    messages: dict[str, list[tuple[int, Any]]] = {}
    with path.open("rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            assert schema is not None and (channel.topic, schema.name) in SCHEMAS.items()
            assert channel.message_encoding == "protobuf" and schema.encoding == "protobuf"
            messages.setdefault(channel.topic, []).append((message.log_time, decoded))
    return messages


def recorded_frames(depth_mcap: Path) -> list[tuple[int, np.ndarray]]:
    """(timestamp ns, (H, W) uint16 millimetres) of each DepthAI ImgFrame of a recording, from its bytes."""
    frames = []
    with depth_mcap.open("rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        for _, _, _, image in reader.iter_decoded_messages(log_time_order=False):
            width, height = image.fb.width, image.fb.height
            assert image.fb.stride in (0, 2 * width)
            raw = np.frombuffer(image.data, dtype="<u2", count=width * height).reshape(height, width)
            frames.append((image.ts.sec * 10**9 + image.ts.nsec, raw))
    return frames


def quaternion_matrix(x: float, y: float, z: float, w: float) -> np.ndarray:
    """The rotation matrix of a unit quaternion (Hamilton, scalar last), written out."""
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def assert_depth(image: Any, expected_mm: np.ndarray) -> None:
    height, width = expected_mm.shape
    assert (image.frame_id, image.encoding, image.width, image.height, image.step) == (
        "camera", "16UC1", width, height, 2 * width,
    )  # fmt: skip
    decoded = np.frombuffer(image.data, dtype="<u2").reshape(height, width)
    np.testing.assert_array_equal(decoded, np.where(expected_mm == SATURATED, 0, expected_mm))


def assert_transform(transform: Any, pose: np.ndarray) -> None:
    assert (transform.parent_frame_id, transform.child_frame_id) == ("world", "camera")
    t, q = transform.translation, transform.rotation
    np.testing.assert_allclose([t.x, t.y, t.z], pose[:3, 3], atol=1e-6)
    np.testing.assert_allclose(quaternion_matrix(q.x, q.y, q.z, q.w), pose[:3, :3], atol=1e-6)


def assert_cloud_and_regions(exported: Exported, expected: CloudSnapshot, stamp_ns: int) -> None:
    [(log_time, cloud)] = exported.messages["/fused/cloud"]
    assert log_time == stamp_ns and cloud.frame_id == "world" and cloud.point_stride == 16
    assert [(f.name, f.offset, f.type) for f in cloud.fields] == [
        ("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("confidence", 12, 7),  # 7: FLOAT32
    ]  # fmt: skip
    points = np.frombuffer(cloud.data, dtype="<f4").reshape(-1, 4)
    assert len(points) == len(expected) == exported.summary["cells"] > 100
    np.testing.assert_array_equal(points[:, :3], expected.positions.astype(np.float32))
    np.testing.assert_array_equal(points[:, 3], expected.confidence)

    regions = low_confidence_regions(expected)
    [(log_time, update)] = exported.messages["/fused/regions"]
    assert log_time == stamp_ns and len(update.entities) == len(regions) == exported.summary["regions"]
    assert {r.kind for r in regions} == {"uncertain", "sparse"}
    colours = {"uncertain": (1.0, 0x8C / 255, 0x1A / 255), "sparse": (0xD2 / 255, 0x3C / 255, 1.0)}
    for entity, region in zip(update.entities, regions, strict=True):
        [cube] = entity.cubes
        assert entity.id == f"region-{region.id}" and entity.frame_id == "world"
        assert {kv.key: kv.value for kv in entity.metadata}["kind"] == f'"{region.kind}"'
        position, size = cube.pose.position, cube.size
        np.testing.assert_allclose([position.x, position.y, position.z], (region.bbox_min + region.bbox_max) / 2)
        np.testing.assert_allclose([size.x, size.y, size.z], region.bbox_max - region.bbox_min + VOXEL_M)
        np.testing.assert_allclose([cube.color.r, cube.color.g, cube.color.b], colours[region.kind], atol=1e-6)


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Exported:
    return export(sample_path(DEFAULT_RECORDING), tmp_path_factory.mktemp("export") / "redkitchen.mcap")


def test_a_recording_exports_every_frame_with_its_depth_intrinsics_and_pose(recording: Exported) -> None:
    source = sample_path(DEFAULT_RECORDING)
    frames = recorded_frames(source / "depth.mcap")
    table = np.loadtxt(source / "poses.txt")  # t tx ty tz qx qy qz qw, one row per frame
    assert len(frames) == len(table) == 45
    counts = {"/camera/depth": 45, "/camera/calibration": 45, "/tf": 45, "/fused/cloud": 1, "/fused/regions": 1}
    assert {topic: len(m) for topic, m in recording.messages.items()} == counts == recording.summary["topics"]
    assert recording.summary["frames"] == recording.summary["frames_with_pose"] == 45
    assert recording.progress == [(k, 45) for k in range(1, 46)]
    for k, (stamp_ns, raw) in enumerate(frames):
        (image_time, image), (calib_time, calibration), (tf_time, transform) = (
            recording.messages[topic][k] for topic in ("/camera/depth", "/camera/calibration", "/tf")
        )
        assert image_time == calib_time == tf_time == stamp_ns
        for message in (image, calibration, transform):
            assert message.timestamp.seconds * 10**9 + message.timestamp.nanos == stamp_ns
        assert_depth(image, raw)
        assert (calibration.frame_id, calibration.width, calibration.height) == ("camera", 640, 480)
        assert calibration.distortion_model == "plumb_bob" and list(calibration.D) == [0.0] * 5
        assert list(calibration.K) == KINECT_K
        assert list(calibration.P) == [*KINECT_K[:3], 0, *KINECT_K[3:6], 0, *KINECT_K[6:], 0]
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = quaternion_matrix(*table[k, 4:]), table[k, 1:4]
        assert abs(table[k, 0] * 1e9 - stamp_ns) < 5e6  # the pose file's stamp is the frame's
        assert_transform(transform, pose)


def test_a_recording_exports_its_fused_cloud_with_confidence_and_its_regions_as_cubes(recording: Exported) -> None:
    session = ScanSession(voxel_size=VOXEL_M, points_options=POINTS_OPTIONS)
    for frame in open_source("recording", path=sample_path(DEFAULT_RECORDING)):
        session.add_frame(frame)
    expected = session.snapshot()
    assert recording.summary["points"] == session.summary.points
    last = recording.messages["/camera/depth"][-1][0]
    assert_cloud_and_regions(recording, expected, last)


def pushed(frames: list[Any], url: str) -> Iterator[Any]:
    """Push frames as PNG with intrinsics and pose, but no timestamp (the server stamps them with its receive
    time); the last one without a pose, so the server registers it. Yields each frame as the server stored it (its
    timestamp aside)."""
    for k, frame in enumerate(frames):
        with_pose = k < len(frames) - 1
        query = "&".join(
            part
            for part in frame_query(frame).split("&")
            if not part.startswith("timestamp=") and (with_pose or not part.startswith("pose="))
        )
        status, answer = call("POST", f"{url}?{query}", token=ALPHA, body=png16(frame.depth), content_type="image/png")
        assert status == 202, answer
        stored = as_the_server_sees_it(frame)
        yield dataclasses.replace(stored, pose=stored.pose if with_pose else None)


def test_a_session_folder_pushed_to_a_real_server_exports_with_each_frames_own_pose(tmp_path: Path) -> None:
    frames = list(open_source("recording", path=sample_path(DEFAULT_RECORDING)))[:3]
    env = {"SCANFUSE_TOKENS": f"alpha={ALPHA}", "SCANFUSE_DATA_DIR": str(tmp_path / "data")}
    with running_server(tmp_path / "serve.log", env, "--no-default-session") as base:
        status, created = call(
            "POST", f"{base}/sessions", token=ALPHA, body={"source": {"kind": "push"}, "voxel_size_m": VOXEL_M}
        )
        assert status == 201
        before_ns = time.time_ns()
        stored = list(pushed(frames, f"{base}/sessions/{created['id']}/frames"))
        after_ns = time.time_ns()
        exported = export(tmp_path / "data" / "sessions" / created["id"], tmp_path / "session.mcap")

    assert exported.summary["kind"] == "session" and exported.progress == [(1, 3), (2, 3), (3, 3)]
    counts = {"/camera/depth": 3, "/camera/calibration": 3, "/tf": 2, "/fused/cloud": 1, "/fused/regions": 1}
    assert {topic: len(m) for topic, m in exported.messages.items()} == counts == exported.summary["topics"]
    stamps = [log_time for log_time, _ in exported.messages["/camera/depth"]]
    assert before_ns <= stamps[0] < stamps[1] < stamps[2] <= after_ns  # the server's receive times, in order
    for frame, (_, image) in zip(stored, exported.messages["/camera/depth"], strict=True):
        raw = np.where(np.isfinite(frame.depth), np.round(frame.depth * 1000), SATURATED).astype(np.uint16)
        assert_depth(image, raw)
    # each transform is its own frame's pose, at its frame's time
    assert not np.allclose(stored[0].pose, stored[1].pose, atol=1e-6)
    for frame, stamp, (log_time, transform) in zip(stored[:2], stamps, exported.messages["/tf"], strict=False):
        assert log_time == stamp
        assert_transform(transform, frame.pose)

    session = ScanSession(voxel_size=VOXEL_M, points_options=POINTS_OPTIONS)
    for frame in stored:
        session.add_frame(frame)
    assert session.summary.frames_rejected == exported.summary["frames_rejected"]  # ICP's verdict on the last
    assert_cloud_and_regions(exported, session.snapshot(), stamps[-1])


def test_a_source_that_is_neither_is_refused_by_name_and_writes_nothing(tmp_path: Path) -> None:
    out = tmp_path / "out.mcap"
    folder = tmp_path / "not-a-scan"
    folder.mkdir()
    (folder / "notes.txt").write_text("hello\n")
    junk = tmp_path / "junk.tar"
    junk.write_bytes(b"\x00not a tar archive" * 100)
    replayed = tmp_path / "replayed-session"
    replayed.mkdir()
    (replayed / "session.json").write_text('{"source": {"kind": "recording", "path": "/somewhere/kitchen"}}')
    for bad in (folder, junk, tmp_path / "missing", replayed):
        with pytest.raises(ValueError, match=str(bad)):
            export_foxglove(bad, out)
        assert list(tmp_path.glob("out.mcap*")) == []
    with pytest.raises(ValueError, match="/somewhere/kitchen"):
        export_foxglove(replayed, out)


def test_a_recording_that_breaks_mid_way_leaves_the_previous_file_untouched(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("SCANFUSE_INGEST__STRIDE", "4")
    source = sample_path(DEFAULT_RECORDING)
    damaged = tmp_path / "damaged"
    shutil.copytree(source, damaged)
    data = bytearray((source / "depth.mcap").read_bytes())
    data[len(data) // 3] ^= 0xFF  # a flipped byte a third of the way in: that chunk fails its CRC
    (damaged / "depth.mcap").write_bytes(bytes(data))
    out = tmp_path / "scan.mcap"
    out.write_bytes(b"the previous export")
    calls: list[int] = []
    with pytest.raises(ValueError, match="corrupt or truncated"):
        export_foxglove(damaged, out, voxel_size_m=0.2, progress=lambda done, total: calls.append(done))
    assert calls  # it failed after writing frames, not before
    assert out.read_bytes() == b"the previous export"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["damaged", "scan.mcap"]


def test_a_packed_recording_exports_like_its_folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SCANFUSE_INGEST__STRIDE", "4")
    source = sample_path(DEFAULT_RECORDING)
    packed = tmp_path / "redkitchen.tar"
    with tarfile.open(packed, "w") as tar:  # as DepthAI packs its recordings: the files in one folder
        tar.add(source, arcname="redkitchen")
    summary = export_foxglove(packed, tmp_path / "packed.mcap", voxel_size_m=0.2)
    assert summary["kind"] == "recording" and summary["frames"] == summary["frames_with_pose"] == 45
    images = read_back(tmp_path / "packed.mcap")["/camera/depth"]
    for (stamp_ns, raw), (log_time, image) in zip(recorded_frames(source / "depth.mcap"), images, strict=True):
        assert log_time == stamp_ns
        assert_depth(image, raw)


def test_scanfuse_export_writes_the_same_file_as_the_function_and_refuses_bad_arguments(
    recording: Exported, tmp_path: Path
) -> None:
    import json
    import os
    import subprocess
    import sys

    script = shutil.which("scanfuse", path=os.path.dirname(sys.executable))
    assert script is not None
    out = tmp_path / "cli.mcap"
    env = {**os.environ, "SCANFUSE_INGEST__STRIDE": str(STRIDE)}
    command = [script, "export", str(sample_path(DEFAULT_RECORDING)), str(out), "--voxel-size", str(VOXEL_M)]
    done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=280)
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout[done.stdout.index("{") :])
    for key in ("frames", "frames_with_pose", "points", "cells", "regions", "topics"):
        assert summary[key] == recording.summary[key], key
    assert {topic: len(m) for topic, m in read_back(out).items()} == recording.summary["topics"]

    bad = subprocess.run([*command[:4], "--voxel-size", "0"], env=env, capture_output=True, text=True, timeout=60)
    missing = subprocess.run(
        [script, "export", str(tmp_path / "nothing"), str(tmp_path / "x.mcap")], capture_output=True, text=True
    )
    assert bad.returncode == 2 and "--voxel-size must be positive" in bad.stderr
    assert missing.returncode == 1 and "no such session or recording" in missing.stderr
    assert not (tmp_path / "x.mcap").exists()
