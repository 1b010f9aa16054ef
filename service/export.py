"""``scanfuse export``: a session folder or a recording as an MCAP file in Foxglove's well-known schemas.

Foxglove opens the file as it is; so does Rerun (0.46 maps the images, calibrations, transforms and the cloud to
its own types and keeps the scene cubes as raw messages). Topics, all protobuf:

    /camera/depth        foxglove.RawImage           one per frame: 16UC1 millimetres, 0 = no measurement
    /camera/calibration  foxglove.CameraCalibration  one per frame: K, P = [K | 0], no rectification
    /tf                  foxglove.FrameTransform     one per frame with a pose: world <- camera
    /fused/cloud         foxglove.PointCloud         once, at the last frame's time: x y z confidence (float32)
    /fused/regions       foxglove.SceneUpdate        once, at the same time: one cube per low-confidence region

Each frame's messages carry its timestamp (as the message's timestamp and as the MCAP log time). The cloud is
fused the way ``scanfuse replay`` fuses it (``service.pipeline.ScanSession``, settings from ``SCANFUSE_*``);
frames without a pose are registered for the cloud but get no transform. A session folder is read with
``service.storage.journal.read_journal``, which pairs each frame with its own record (pose), so frames pushed without
a timestamp (all stamped 0) keep their own poses.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterable, Sized
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import foxglove
import numpy as np
from foxglove import channels
from foxglove.messages import (
    CameraCalibration,
    Color,
    CubePrimitive,
    FrameTransform,
    KeyValuePair,
    PackedElementField,
    PackedElementFieldNumericType,
    PointCloud,
    Pose,
    Quaternion,
    RawImage,
    SceneEntity,
    SceneUpdate,
    Timestamp,
    Vector3,
)
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from fusion import CloudSnapshot, Region, low_confidence_regions
from ingest import DepthFrame, Frame, open_source
from ingest.images import SATURATED_CODE, metres_to_depth_units
from ingest.recording import DEPTH_STREAM, is_recording
from service.outputs import region_to_dict
from service.pipeline import ScanSession
from service.settings import Settings, points_options
from service.storage.frame_records import FRAMES_FILE
from service.storage.journal import read_journal
from service.storage.records import SESSION_FILE

DEPTH_TOPIC = "/camera/depth"
CALIBRATION_TOPIC = "/camera/calibration"
TRANSFORM_TOPIC = "/tf"
CLOUD_TOPIC = "/fused/cloud"
REGIONS_TOPIC = "/fused/regions"
CAMERA_FRAME = "camera"
WORLD_FRAME = "world"
DEPTH_ENCODING = "16UC1"  # millimetres, as DepthAI's StereoDepth and Kinect write them (REP 118)
DEPTH_UNIT_M = 0.001
# RGBA of each region kind, the live page's colours (service/web/static/app.js KIND_COLOURS), half transparent
REGION_COLOURS = {"uncertain": (1.0, 0x8C / 255, 0x1A / 255, 0.5), "sparse": (0xD2 / 255, 0x3C / 255, 1.0, 0.5)}

Progress = Callable[[int, int | None], None]


class _Channel(Protocol):
    def topic(self) -> str: ...
    def log(self, message: Any, *, log_time: int | None = None, sink_id: int | None = None) -> None: ...


@dataclass
class _Source:
    """Frames of a source, what it is, and how many frames it holds (None: not known before reading)."""

    path: Path
    kind: str
    frames: Iterable[Frame]
    total: int | None


@dataclass
class _Channels:
    """One channel per topic, bound to a context of their own, so that concurrent exports never mix."""

    context: foxglove.Context
    depth: channels.RawImageChannel
    calibration: channels.CameraCalibrationChannel
    transform: channels.FrameTransformChannel
    cloud: channels.PointCloudChannel
    regions: channels.SceneUpdateChannel
    counts: dict[str, int] = field(default_factory=dict)

    @classmethod
    def create(cls) -> _Channels:
        context = foxglove.Context()
        return cls(
            context=context,
            depth=channels.RawImageChannel(DEPTH_TOPIC, context=context),
            calibration=channels.CameraCalibrationChannel(CALIBRATION_TOPIC, context=context),
            transform=channels.FrameTransformChannel(TRANSFORM_TOPIC, context=context),
            cloud=channels.PointCloudChannel(CLOUD_TOPIC, context=context),
            regions=channels.SceneUpdateChannel(REGIONS_TOPIC, context=context),
        )

    def log(self, channel: _Channel, message: Any, stamp_ns: int) -> None:
        """Log ``message`` at ``stamp_ns`` (the MCAP log time) and count it."""
        channel.log(message, log_time=stamp_ns)
        self.counts[channel.topic()] = self.counts.get(channel.topic(), 0) + 1


def export_foxglove(
    source: Path,
    out: Path,
    *,
    voxel_size_m: float = 0.01,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Write ``source`` (a session folder or a recording folder/.tar) to ``out`` as a Foxglove MCAP file.

    voxel_size_m > 0: cell size of the fused cloud. progress(done, total) is called after each frame (total
    None when the source does not say). The file appears complete or not at all: it is written to
    ``<out>.partial`` and renamed (an existing ``out`` is replaced). ValueError naming the path for a source
    that is neither, or a frame that cannot be stored. Returns a summary: source, kind, out, voxel_size_m,
    frames, frames_rejected (by registration), frames_with_pose, points (measured points fused), cells
    (points of the exported cloud), regions, depth_encoding, topics (message count per topic).
    """
    source, out = Path(source), Path(out)
    settings = Settings()
    session = ScanSession(  # ValueError for a bad voxel size, before anything is opened
        voxel_size=voxel_size_m, fidelity=settings.fusion.fidelity, points_options=points_options(settings)
    )
    if out.is_dir():
        raise ValueError(f"{out}: is a folder; give the path of the .mcap file to write")
    if not out.parent.is_dir():
        raise ValueError(f"{out}: its folder {out.parent} does not exist")
    opened = _open_frames(source)
    partial = out.with_name(out.name + ".partial")
    try:
        summary = _write(opened, session, settings, partial, progress)
        _fsync(partial)
        os.replace(partial, out)
    except BaseException:
        partial.unlink(missing_ok=True)
        raise
    return {"source": str(source), "kind": opened.kind, "out": str(out), "voxel_size_m": voxel_size_m, **summary}


def _write(
    opened: _Source, session: ScanSession, settings: Settings, path: Path, progress: Progress | None
) -> dict[str, Any]:
    """Log every frame, then the fused cloud and its regions, into a new MCAP file at ``path``."""
    out = _Channels.create()
    done = with_pose = 0
    last_ns = 0
    with foxglove.open_mcap(path, allow_overwrite=True, context=out.context):
        for frame in opened.frames:
            if not isinstance(frame, DepthFrame):
                raise ValueError(f"{opened.path}: frame #{frame.seq} is a {type(frame).__name__}, not a depth image")
            stamp_ns = nanoseconds(frame.timestamp, where=f"{opened.path} frame #{frame.seq}")
            out.log(out.depth, depth_image(frame, stamp_ns=stamp_ns), stamp_ns)
            out.log(out.calibration, camera_calibration(frame, stamp_ns=stamp_ns), stamp_ns)
            if frame.pose is not None:
                out.log(out.transform, camera_transform(frame.pose, stamp_ns=stamp_ns), stamp_ns)
                with_pose += 1
            session.add_frame(frame)
            done += 1
            last_ns = max(last_ns, stamp_ns)
            if progress is not None:
                progress(done, opened.total)
        snapshot = session.snapshot()
        regions = low_confidence_regions(snapshot, **settings.regions.model_dump())
        out.log(out.cloud, point_cloud(snapshot, stamp_ns=last_ns), last_ns)
        out.log(out.regions, region_cubes(regions, stamp_ns=last_ns, voxel_size_m=snapshot.voxel_size), last_ns)
    return {
        "frames": done,
        "frames_rejected": session.summary.frames_rejected,
        "frames_with_pose": with_pose,
        "points": session.summary.points,
        "cells": len(snapshot),
        "regions": len(regions),
        "depth_encoding": DEPTH_ENCODING,
        "topics": dict(out.counts),
    }


def _open_frames(source: Path) -> _Source:
    """The frames of a session folder (poses from its frames.jsonl) or of a recording; ValueError otherwise."""
    if not source.exists():
        raise ValueError(f"{source}: no such session folder or recording")
    if source.is_dir() and (source / SESSION_FILE).is_file():
        if not (source / DEPTH_STREAM).is_file() or not (source / FRAMES_FILE).is_file():
            raise ValueError(f"{source}: {_why_no_frames(source)}")
        # read_journal pairs each frame with its own record, so unstamped pushed frames keep their poses
        frames = read_journal(source)
        if not frames:
            raise ValueError(f"{source}: the session's journal holds no readable frames")
        return _Source(source, "session", frames, len(frames))
    if source.is_dir() and not is_recording(source):
        raise ValueError(
            f"{source}: not a session folder ({SESSION_FILE} with its frames) or a recording ({DEPTH_STREAM})"
        )
    frames_ = open_source("recording", path=source)  # RecordingError (a ValueError) names a bad .tar or file
    total = len(frames_) if isinstance(frames_, Sized) else getattr(frames_, "frame_count", None)
    return _Source(source, "recording", frames_, total)


def _why_no_frames(folder: Path) -> str:
    """Why a session folder holds no journal: a push session that has no frames yet, or a session that
    replayed a source (named in its session.json), which is what to export instead."""
    try:
        source = json.loads((folder / SESSION_FILE).read_text()).get("source")
    except (OSError, ValueError, AttributeError):
        source = None
    kind, path = (source.get("kind"), source.get("path")) if isinstance(source, dict) else (None, None)
    if kind == "push":
        return "the push session has no frames yet"
    if path:
        return f"the session replayed the {kind} {path}, which keeps its frames: export that"
    return f"the session keeps no frames of its own (its source: {kind or 'unknown'})"


def nanoseconds(seconds: float, *, where: str) -> int:
    """Seconds as nanoseconds (the MCAP log time); ValueError for a time a foxglove.Timestamp cannot hold."""
    if not (np.isfinite(seconds) and 0 <= seconds < 2**32):
        raise ValueError(f"{where}: timestamp {seconds!r} s is outside 0 .. 2^32 s, which Foxglove's times hold")
    return round(seconds * 1e9)


def _timestamp(stamp_ns: int) -> Timestamp:
    return Timestamp(stamp_ns // 10**9, stamp_ns % 10**9)


def depth_millimetres(depth: NDArray[np.float32]) -> NDArray[np.uint16]:
    """(H, W) float32 metres -> (H, W) uint16 millimetres; every pixel without a distance (0, NaN, +inf
    saturated, beyond 65.534 m) is 0, the "no measurement" of integer depth images (REP 118)."""
    raw = metres_to_depth_units(depth, metres_per_unit=DEPTH_UNIT_M)
    raw[raw == SATURATED_CODE] = 0
    return raw


def _image_header(frame: DepthFrame, stamp_ns: int) -> dict[str, Any]:
    """The fields a camera's image and its calibration share: time, camera frame, size in pixels."""
    height, width = frame.shape
    return {"timestamp": _timestamp(stamp_ns), "frame_id": CAMERA_FRAME, "width": width, "height": height}


def depth_image(frame: DepthFrame, *, stamp_ns: int) -> RawImage:
    """The frame's depth as a foxglove.RawImage (16UC1 little-endian millimetres) in the camera frame."""
    data = depth_millimetres(frame.depth).astype("<u2").tobytes()
    return RawImage(**_image_header(frame, stamp_ns), encoding=DEPTH_ENCODING, step=2 * frame.shape[1], data=data)


def camera_calibration(frame: DepthFrame, *, stamp_ns: int) -> CameraCalibration:
    """The frame's pinhole intrinsics as a foxglove.CameraCalibration: K, P = [K | 0], R = I, and the
    frame's OpenCV distortion as plumb_bob (up to 5 coefficients; none: zeros) or rational_polynomial (8)."""
    coefficients = [] if frame.distortion is None else [float(v) for v in frame.distortion[:8]]
    model, length = ("plumb_bob", 5) if len(coefficients) <= 5 else ("rational_polynomial", 8)
    projection = np.hstack([frame.K, np.zeros((3, 1))])
    return CameraCalibration(
        **_image_header(frame, stamp_ns),
        distortion_model=model,
        D=coefficients + [0.0] * (length - len(coefficients)),
        K=frame.K.ravel().tolist(),
        R=np.eye(3).ravel().tolist(),
        P=projection.ravel().tolist(),
    )


def camera_transform(pose: NDArray[np.float64], *, stamp_ns: int) -> FrameTransform:
    """A camera-to-world pose (4, 4) as a foxglove.FrameTransform from world (parent) to camera (child)."""
    x, y, z, w = Rotation.from_matrix(pose[:3, :3]).as_quat()
    tx, ty, tz = (float(v) for v in pose[:3, 3])
    return FrameTransform(
        timestamp=_timestamp(stamp_ns),
        parent_frame_id=WORLD_FRAME,
        child_frame_id=CAMERA_FRAME,
        translation=Vector3(x=tx, y=ty, z=tz),
        rotation=Quaternion(x=float(x), y=float(y), z=float(z), w=float(w)),
    )


_CLOUD_FIELDS = ("x", "y", "z", "confidence")


def point_cloud(snapshot: CloudSnapshot, *, stamp_ns: int) -> PointCloud:
    """The fused cloud's N cells as a foxglove.PointCloud in the world frame: x y z (metres) and confidence
    (1 - 3 lambda, Eq. 6), each float32, 16 bytes a point."""
    points = np.empty((len(snapshot), len(_CLOUD_FIELDS)), dtype="<f4")
    points[:, :3] = snapshot.positions
    points[:, 3] = snapshot.confidence
    fields = [
        PackedElementField(name=name, offset=4 * k, type=PackedElementFieldNumericType.Float32)
        for k, name in enumerate(_CLOUD_FIELDS)
    ]
    return PointCloud(
        timestamp=_timestamp(stamp_ns),
        frame_id=WORLD_FRAME,
        pose=Pose(position=_vector((0, 0, 0)), orientation=_identity()),
        point_stride=points.itemsize * points.shape[1],
        fields=fields,
        data=points.tobytes(),
    )


def region_cubes(regions: list[Region], *, stamp_ns: int, voxel_size_m: float) -> SceneUpdate:
    """Low-confidence regions as a foxglove.SceneUpdate: an entity ``region-<id>`` per region holding one cube,
    the box of its cell positions grown by one cell (so a flat region stays visible), coloured by kind, with
    the region's numbers (service.outputs.region_to_dict) as metadata."""
    entities = []
    for region in regions:
        centre = (region.bbox_min + region.bbox_max) / 2
        size = region.bbox_max - region.bbox_min + voxel_size_m
        r, g, b, a = REGION_COLOURS[region.kind]
        cube = CubePrimitive(
            pose=Pose(position=_vector(centre), orientation=_identity()),
            size=_vector(size),
            color=Color(r=r, g=g, b=b, a=a),
        )
        metadata = [KeyValuePair(key=key, value=json.dumps(value)) for key, value in region_to_dict(region).items()]
        entities.append(
            SceneEntity(
                timestamp=_timestamp(stamp_ns),
                frame_id=WORLD_FRAME,
                id=f"region-{region.id}",
                cubes=[cube],
                metadata=metadata,
            )
        )
    return SceneUpdate(entities=entities)


def _vector(values: Any) -> Vector3:
    x, y, z = (float(v) for v in values)
    return Vector3(x=x, y=y, z=z)


def _identity() -> Quaternion:
    return Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)


def _fsync(path: Path) -> None:
    with open(path, "rb") as handle:
        os.fsync(handle.fileno())
