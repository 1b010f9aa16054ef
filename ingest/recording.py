"""The recording format: DepthAI's own MCAP files plus calibration, poses and a small manifest.

A recording is a folder (or a .tar of one, as DepthAI packs its recordings) holding

    depth.mcap               RAW16 depth frames written by DepthAI's RecordMessage node in LZ4 chunks (a session
                             journal writes one chunk per frame; older ones bare messages, read alike)
                             (protobuf dai.proto.img_frame.ImgFrame, intrinsics in each frame's transformation)
    confidence.mcap          optional RAW8 StereoDepth confidence maps, paired by sequence number
    calibration.json         DepthAI's calibration (CalibrationHandler.eepromToJsonFile)
    poses.txt                optional camera poses, TUM trajectory format: t tx ty tz qx qy qz qw (camera to world)
    scanfuse-recording.json  optional manifest: sensor id, noise model, depth unit, stereo settings, provenance

Without a manifest the recording is taken to come from an OAK's StereoDepth (stereo noise from the
calibrated baseline, DepthAI's defaults: millimetres, subpixel with 5 fractional bits).
"""

from __future__ import annotations

import io
import json
import logging
import math
import shutil
import struct
import tarfile
import tempfile
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusion.poses import check_rigid
from ingest.errors import CalibrationError, FrameError, RecordingError
from ingest.frames import DepthFrame
from ingest.images import depth_units_to_metres, metres_to_depth_units
from ingest.noise import NoiseModel, noise_model_from_dict
from ingest.trajectories import format_tum_trajectory, read_tum_trajectory

FloatArray = NDArray[np.float64]
logger = logging.getLogger("scanfuse.recording")

FORMAT = "scanfuse-recording/1"
MANIFEST = "scanfuse-recording.json"
DEPTH_STREAM = "depth.mcap"
CONFIDENCE_STREAM = "confidence.mcap"
CALIBRATION = "calibration.json"
POSES = "poses.txt"
IMG_FRAME_SCHEMA = "dai.proto.img_frame.ImgFrame"
_RAW16 = "RAW16"
_RAW8 = "RAW8"


@dataclass(frozen=True)
class Manifest:
    """What the MCAP files do not say: which sensor, which noise model, which depth unit."""

    sensor_id: str = "oak"
    noise: dict[str, Any] | None = None
    depth_unit_m: float = 0.001
    subpixel: bool = True
    fractional_bits: int = 5
    frame_count: int | None = None
    provenance: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> str:
        data = {
            "format": FORMAT,
            "sensor_id": self.sensor_id,
            "noise": self.noise,
            "depth_unit_m": self.depth_unit_m,
            "stereo": {"subpixel": self.subpixel, "fractional_bits": self.fractional_bits},
            "frame_count": self.frame_count,
            "provenance": self.provenance,
            **self.extra,
        }
        return json.dumps(data, indent=2) + "\n"

    @classmethod
    def from_json(cls, text: str, where: str) -> Manifest:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise RecordingError(f"{where}: the manifest is not valid JSON: {exc}") from None
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise RecordingError(f"{where}: not a {FORMAT} manifest (format is {data.get('format')!r})")
        stereo = data.get("stereo") or {}
        try:
            unit = float(data.get("depth_unit_m", 0.001))
            if not (math.isfinite(unit) and unit > 0):
                raise ValueError(unit)
            return cls(
                sensor_id=str(data.get("sensor_id", "oak")),
                noise=data.get("noise"),
                depth_unit_m=unit,
                subpixel=bool(stereo.get("subpixel", True)),
                fractional_bits=int(stereo.get("fractional_bits", 5)),
                frame_count=None if data.get("frame_count") is None else int(data["frame_count"]),
                provenance=str(data.get("provenance", "")),
            )
        except (TypeError, ValueError) as exc:
            raise RecordingError(f"{where}: bad manifest field: {exc}") from None


class _Files:
    """The parts of a recording, from a folder or a .tar; a context manager that closes what it opened."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._stack = ExitStack()
        self._tar: tarfile.TarFile | None = None
        self._members: dict[str, tarfile.TarInfo] = {}
        if path.is_dir():
            return
        if not path.exists():
            raise RecordingError(f"{path}: no such recording (a folder or a .tar)")
        try:
            self._tar = self._stack.enter_context(tarfile.open(path))
            members = self._tar.getmembers()
        except (tarfile.TarError, OSError) as exc:
            self._stack.close()
            raise RecordingError(f"{path}: not a recording folder and not a readable .tar: {exc}") from None
        for member in members:
            if member.isfile():
                self._members.setdefault(Path(member.name).name, member)

    def __enter__(self) -> _Files:
        return self

    def __exit__(self, *exc: object) -> None:
        self._stack.close()

    def names(self) -> list[str]:
        if self._tar is None:
            return sorted(p.name for p in self.path.iterdir() if p.is_file())
        return sorted(self._members)

    def open(self, name: str) -> IO[bytes]:
        """A binary stream, closed with this object."""
        if self._tar is None:
            return self._stack.enter_context((self.path / name).open("rb"))
        stream = self._tar.extractfile(self._members[name])
        if stream is None:
            raise RecordingError(f"{self.path}: {name} is not a regular file in the archive")
        return self._stack.enter_context(stream)

    def text(self, name: str) -> str:
        try:
            return self.open(name).read().decode("utf-8")
        except UnicodeDecodeError:
            raise RecordingError(f"{self.path}/{name}: not UTF-8 text") from None


class RecordingReader:
    """Depth frames of a recording, in file order; an iterable and a context manager.

    realtime: sleep so frames come at the recorded rate (by their timestamps); otherwise as fast as possible.
    loop: start again at the end (sequence numbers repeat). pose_tolerance_s: how far a pose's timestamp may
    be from its frame's. noise: override the noise model of the manifest. use_poses=False ignores poses.txt.
    Corrupt files raise RecordingError at the first bad record, after the frames before it. An MCAP without a
    footer ends at its last whole record: an open journal, or one whose writer died mid-record (the torn bytes
    after it are left out, with a warning saying how many); in a file with a footer, a record that runs past the
    end is damage and raises.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        realtime: bool = False,
        loop: bool = False,
        pose_tolerance_s: float = 0.005,
        noise: NoiseModel | None = None,
        use_poses: bool = True,
    ) -> None:
        self.path = Path(path)
        self.realtime = realtime
        self.loop = loop
        self.pose_tolerance_s = pose_tolerance_s
        with _Files(self.path) as files:
            names = files.names()
            if DEPTH_STREAM not in names:
                raise RecordingError(f"{self.path}: no {DEPTH_STREAM} in the recording (found: {', '.join(names)})")
            calib_name = next((n for n in (CALIBRATION, "calib.json") if n in names), None)
            if calib_name is None:
                raise CalibrationError(f"{self.path}: the recording has no {CALIBRATION}")
            self.manifest = (
                Manifest.from_json(files.text(MANIFEST), f"{self.path}/{MANIFEST}") if MANIFEST in names else Manifest()
            )
            from ingest.depthai_io import load_calibration

            self.calibration = load_calibration(self.path / calib_name, text=files.text(calib_name))
            self.noise = noise if noise is not None else self._noise_model()
            self.frame_count = _count_frames(files.open(DEPTH_STREAM))
            self.has_confidence = CONFIDENCE_STREAM in names
            self.pose_stamps: FloatArray | None = None
            self.poses: FloatArray | None = None
            self.poses_by_order = False
            if POSES in names and use_poses:
                self.pose_stamps, self.poses = read_tum_trajectory(
                    files.text(POSES), f"{self.path}/{POSES}", error=RecordingError
                )
                if self.frame_count is not None and len(self.poses) < self.frame_count:
                    raise RecordingError(
                        f"{self.path}/{POSES}: {len(self.poses)} poses for {self.frame_count} frames; "
                        "every frame needs a pose (or remove the pose file)"
                    )
                # Repeated stamps (frames pushed without a timestamp to an older server were all stamped 0.0) cannot
                # pair poses by time: then the k-th pose belongs to the k-th frame, which needs one pose per frame.
                self.poses_by_order = bool(np.any(np.diff(self.pose_stamps) <= 0))
                if self.poses_by_order and self.frame_count is not None and len(self.poses) != self.frame_count:
                    raise RecordingError(
                        f"{self.path}/{POSES}: repeated timestamps and {len(self.poses)} poses for "
                        f"{self.frame_count} frames: cannot tell which pose belongs to which frame"
                    )

    def _noise_model(self) -> NoiseModel:
        where = f"{self.path}/{MANIFEST}"
        if self.manifest.noise is not None:
            try:
                return noise_model_from_dict(self.manifest.noise)
            except ValueError as exc:
                raise RecordingError(f"{where}: {exc}") from None
        from ingest.depthai_io import stereo_noise_from_calibration

        return stereo_noise_from_calibration(
            self.calibration,
            subpixel=self.manifest.subpixel,
            fractional_bits=self.manifest.fractional_bits,
            where=f"{self.path}/{CALIBRATION}",
        )

    def __iter__(self) -> Iterator[DepthFrame]:
        while True:
            yield from self._one_pass()
            if not self.loop:
                return

    def _one_pass(self) -> Iterator[DepthFrame]:
        start_wall: float | None = None
        start_stamp = 0.0
        with _Files(self.path) as files:
            confidence = self._confidence_maps(files)
            messages = _iter_img_frames(files.open(DEPTH_STREAM), f"{self.path}/{DEPTH_STREAM}")
            for index, message in enumerate(messages):
                frame = self._to_frame(message, confidence, index)
                if self.realtime:
                    if start_wall is None:
                        start_wall, start_stamp = time.monotonic(), frame.timestamp
                    delay = (frame.timestamp - start_stamp) - (time.monotonic() - start_wall)
                    if delay > 0:
                        time.sleep(delay)
                yield frame

    def _confidence_maps(self, files: _Files) -> dict[int, NDArray[np.uint8]]:
        if not self.has_confidence:
            return {}
        maps: dict[int, NDArray[np.uint8]] = {}
        where = f"{self.path}/{CONFIDENCE_STREAM}"
        for message in _iter_img_frames(files.open(CONFIDENCE_STREAM), where):
            maps[int(message.sequenceNum)] = _pixels(message, _RAW8, where)
        return maps

    def _to_frame(self, message: Any, confidence: dict[int, NDArray[np.uint8]], index: int) -> DepthFrame:
        """The ``index``-th message of the depth stream as a frame, with its pose and confidence map."""
        where = f"{self.path}/{DEPTH_STREAM} frame #{message.sequenceNum}"
        timestamp = message.ts.sec + message.ts.nsec * 1e-9
        return depth_frame_from_message(
            message,
            noise=self.noise,
            sensor_id=self.manifest.sensor_id,
            unit_m=self.manifest.depth_unit_m,
            pose=self._pose_at(timestamp, where, index),
            confidence=confidence.get(int(message.sequenceNum)),
            where=where,
        )

    def _pose_at(self, timestamp: float, where: str, index: int) -> FloatArray | None:
        """The pose nearest in time (within ``pose_tolerance_s``), or the ``index``-th when stamps repeat."""
        if self.poses is None or self.pose_stamps is None:
            return None
        if len(self.pose_stamps) == 0:
            raise RecordingError(f"{where}: {POSES} has no poses")
        if self.poses_by_order:
            if index >= len(self.poses):
                raise RecordingError(f"{where}: {POSES} repeats timestamps and has no pose for frame {index + 1}")
            return np.array(self.poses[index])
        nearest = int(np.argmin(np.abs(self.pose_stamps - timestamp)))
        gap = abs(float(self.pose_stamps[nearest]) - timestamp)
        if gap > self.pose_tolerance_s:
            raise RecordingError(
                f"{where}: no pose within {self.pose_tolerance_s * 1e3:.1f} ms of t={timestamp:.6f} s in {POSES} "
                f"(nearest is {gap * 1e3:.1f} ms away)"
            )
        return np.array(self.poses[nearest])


def depth_frame_from_message(
    message: Any,
    *,
    noise: NoiseModel,
    sensor_id: str,
    unit_m: float = 0.001,
    pose: FloatArray | None = None,
    confidence: NDArray[np.uint8] | None = None,
    where: str = "frame",
) -> DepthFrame:
    """A DepthFrame from a decoded ``dai.proto.img_frame.ImgFrame`` protobuf message (RAW16 depth).

    RecordingError naming ``where`` for a wrong pixel type, short pixel data, missing intrinsics or intrinsics
    for another image size.
    """
    raw = _pixels(message, _RAW16, where)
    K = _intrinsics(message, where)
    try:
        return DepthFrame(
            depth=depth_units_to_metres(raw, metres_per_unit=unit_m),
            K=K,
            pose=pose,
            timestamp=message.ts.sec + message.ts.nsec * 1e-9,
            seq=int(message.sequenceNum),
            sensor_id=sensor_id,
            noise=noise,
            distortion=_distortion(message),
            confidence=confidence,
        )
    except FrameError as exc:
        raise RecordingError(f"{where}: {exc}") from None


def _count_frames(stream: IO[bytes]) -> int | None:
    """Message count from the MCAP summary, or None when the summary is missing or damaged."""
    from mcap.reader import SeekingReader

    try:
        summary = SeekingReader(stream).get_summary()
    except Exception:
        return None
    if summary is None or summary.statistics is None:
        return None
    return int(summary.statistics.message_count)


def _iter_img_frames(stream: IO[bytes], where: str) -> Iterator[Any]:
    """Decoded ImgFrame protobuf messages of one MCAP stream, in order; RecordingError on damage."""
    from mcap.exceptions import EndOfFile
    from mcap.reader import NonSeekingReader
    from mcap_protobuf.decoder import DecoderFactory

    watched = _EndWatch(stream)
    # chunk CRCs checked: a damaged byte inside an LZ4 chunk can still decompress, into a wrong frame
    reader = NonSeekingReader(watched, validate_crcs=True, decoder_factories=[DecoderFactory()])  # type: ignore[arg-type]
    messages = reader.iter_decoded_messages(log_time_order=False)  # file order, streamed; sorting loads it all
    count = 0
    checked: set[int] = set()
    while True:
        try:
            schema, _channel, _message, decoded = next(messages)
        except StopIteration:
            break
        except EndOfFile:
            torn = _torn_tail(stream)  # the reader stops at the footer: a file with one was misread, damage
            if torn is None or (not torn and not watched.at_record_boundary):
                raise RecordingError(
                    f"{where}: corrupt or truncated MCAP after {count} frames: a record runs past the end of the file"
                ) from None
            if torn:
                logger.warning(
                    "%s: the MCAP has no footer and ends inside a record (a write cut short): %d bytes after its "
                    "last whole record left out, %d frames read", where, torn, count,
                )  # fmt: skip
            break  # no footer: a journal still open (or its writer killed) ends after its last whole record
        except Exception as exc:  # mcap, lz4 and protobuf each raise their own types on damaged bytes
            raise RecordingError(
                f"{where}: corrupt or truncated MCAP after {count} frames: {type(exc).__name__}: {exc}"
            ) from None
        if schema is None or schema.name != IMG_FRAME_SCHEMA:
            raise RecordingError(
                f"{where}: expected {IMG_FRAME_SCHEMA} messages, found {getattr(schema, 'name', None)}"
            )
        if schema.id not in checked:  # the MCAP carries its own schema: it must have the fields read here
            problem = _schema_problem(decoded.DESCRIPTOR, _IMG_FRAME_FIELDS)
            if problem:
                raise RecordingError(f"{where}: the {IMG_FRAME_SCHEMA} schema in the file is not DepthAI's: {problem}")
            checked.add(schema.id)
        count += 1
        yield decoded
    if count == 0:
        raise RecordingError(f"{where}: the MCAP holds no frames")


_MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEAD = struct.Struct("<BQ")  # opcode, record length
_FOOTER_RECORD = 9 + 20


def _torn_tail(stream: IO[bytes]) -> int | None:
    """How many bytes follow the last whole record of an MCAP that has no footer (a last record cut short; 0 when
    every record ends inside the file); None for a file that ends in a footer or a stream that cannot be walked."""
    try:
        size = stream.seek(0, io.SEEK_END)
        if size >= len(_MAGIC) + _FOOTER_RECORD + len(_MAGIC):
            stream.seek(size - len(_MAGIC) - _FOOTER_RECORD)
            tail = stream.read(_FOOTER_RECORD + len(_MAGIC))
            if tail.endswith(_MAGIC) and _RECORD_HEAD.unpack_from(tail) == (0x02, 20):
                return None
        offset = len(_MAGIC)
        while offset < size:  # record by record, by their lengths only (the reader has parsed them up to here)
            stream.seek(offset)
            head = stream.read(_RECORD_HEAD.size)
            end = (
                offset + _RECORD_HEAD.size + _RECORD_HEAD.unpack(head)[1]
                if len(head) == _RECORD_HEAD.size
                else size + 1
            )
            if end > size:
                return size - offset
            offset = end
    except (OSError, ValueError):
        return None
    return 0


class _EndWatch:
    """A stream that tells whether it ended where a record would begin (MCAP readers read an opcode byte there)."""

    def __init__(self, stream: IO[bytes]) -> None:
        self._stream = stream
        self.at_record_boundary = False

    def read(self, size: int = -1) -> bytes:
        data = self._stream.read(size)
        self.at_record_boundary = size == 1 and not data  # a record's fields are never a lone trailing byte
        return data


_INT, _REAL, _ENUM, _BYTES, _MESSAGE = frozenset({1, 2, 3, 4}), frozenset({5, 6}), 8, 9, 10  # FieldDescriptor.CPPTYPE_*
_MATRIX: dict[str, Any] = {"arrays": ("repeated", {"values": ("repeated", _REAL)})}
# The fields of dai.proto.img_frame.ImgFrame that are read, with their C++ types (a dict: a message's fields).
_IMG_FRAME_FIELDS: dict[str, Any] = {
    "ts": {"sec": _INT, "nsec": _INT},
    "sequenceNum": _INT,
    "fb": {"type": _ENUM, "width": _INT, "height": _INT, "stride": _INT},
    "data": _BYTES,
    "transformation": {
        "transformationMatrix": _MATRIX,
        "sourceIntrinsicMatrix": _MATRIX,
        "distortionCoefficients": {"values": ("repeated", _REAL)},
        "width": _INT,
        "height": _INT,
    },
}


def _schema_problem(descriptor: Any, fields: dict[str, Any], prefix: str = "") -> str:
    """The first field of ``fields`` that ``descriptor`` lacks or holds with another type ("" if none)."""
    for name, expected in fields.items():
        field = descriptor.fields_by_name.get(name)
        repeated = isinstance(expected, tuple)
        kind = expected[1] if repeated else expected
        if field is None:
            return f"no field {prefix}{name}"
        is_repeated = getattr(field, "is_repeated", None)
        if is_repeated is None:
            is_repeated = field.label == 3  # LABEL_REPEATED, before protobuf 5.29
        if bool(is_repeated) != repeated:
            return f"field {prefix}{name} is {'' if is_repeated else 'not '}repeated"
        if isinstance(kind, dict):
            if field.cpp_type != _MESSAGE:
                return f"field {prefix}{name} is not a message"
            problem = _schema_problem(field.message_type, kind, f"{prefix}{name}.")
            if problem:
                return problem
        elif field.cpp_type not in (kind if isinstance(kind, frozenset) else {kind}):
            return f"field {prefix}{name} has type {field.cpp_type}"
    return ""


def _pixels(message: Any, expected: str, where: str) -> NDArray[Any]:
    fb = message.fb
    kind = type(fb).DESCRIPTOR.fields_by_name["type"].enum_type.values_by_number.get(fb.type)
    if kind is None:  # proto3 keeps enum numbers it does not know
        raise RecordingError(f"{where}: unknown pixel type number {fb.type}, expected {expected}")
    type_name = kind.name
    if type_name != expected:
        raise RecordingError(f"{where}: pixel type is {type_name}, expected {expected}")
    dtype = np.uint16 if expected == _RAW16 else np.uint8
    itemsize = np.dtype(dtype).itemsize
    stride = fb.stride or fb.width * itemsize
    needed = stride * (fb.height - 1) + fb.width * itemsize if fb.height else 0
    if fb.width <= 0 or fb.height <= 0 or len(message.data) < needed or stride < fb.width * itemsize:
        raise RecordingError(
            f"{where}: {len(message.data)} bytes of pixel data do not hold a {fb.width}x{fb.height} {expected} image"
        )
    if stride == fb.width * itemsize:
        return np.frombuffer(message.data, dtype=dtype, count=fb.width * fb.height).reshape(fb.height, fb.width)
    padded = np.zeros(stride * fb.height, dtype=np.uint8)
    padded[:needed] = np.frombuffer(message.data, dtype=np.uint8, count=needed)
    return np.ascontiguousarray(padded.reshape(fb.height, stride)[:, : fb.width * itemsize]).view(dtype)


def _matrix(proto: Any) -> FloatArray:
    """A protobuf matrix as a 2-D array; rows of unequal length give an empty one (callers check the shape)."""
    rows = [list(row.values) for row in proto.arrays]
    if len({len(row) for row in rows}) > 1:
        return np.zeros((0, 0))
    return np.array(rows, dtype=np.float64)


def _intrinsics(message: Any, where: str) -> FloatArray:
    t = message.transformation
    if not t.HasField("sourceIntrinsicMatrix"):
        raise RecordingError(f"{where}: the frame carries no intrinsics (ImgTransformation is empty)")
    source = _matrix(t.sourceIntrinsicMatrix)
    transform = _matrix(t.transformationMatrix) if t.HasField("transformationMatrix") else np.eye(3)
    if source.shape != (3, 3) or transform.shape != (3, 3):
        raise RecordingError(f"{where}: malformed intrinsics in the frame's transformation")
    if not (np.isfinite(source).all() and np.isfinite(transform).all()):
        raise RecordingError(f"{where}: the frame's intrinsics hold NaN or infinite values")
    if (t.width, t.height) != (message.fb.width, message.fb.height):
        raise RecordingError(
            f"{where}: intrinsics are for {t.width}x{t.height} but the depth image is "
            f"{message.fb.width}x{message.fb.height}"
        )
    return np.asarray(transform @ source)


def _distortion(message: Any) -> FloatArray | None:
    values = np.asarray(list(message.transformation.distortionCoefficients.values), dtype=np.float64)
    return values if values.size and np.any(values) else None


def write_recording(
    frames: Iterable[DepthFrame],
    out: str | Path,
    *,
    calibration: Any,
    manifest: Manifest,
    progress: Callable[[int], None] | None = None,
    overwrite: bool = False,
    extra_files: dict[str, bytes] | None = None,
) -> int:
    """Write frames through DepthAI's RecordMessage node in a host-only pipeline; returns the frame count.

    ``out`` is a folder, or a path ending in .tar for a packed recording. Depth is stored as RAW16 in
    ``manifest.depth_unit_m`` units. Poses are written when every frame has one. The written MCAP is read
    back and its frame count checked, so a recording that comes back is complete.
    """
    out = Path(out)
    packed = out.suffix == ".tar"
    if out.exists() and not overwrite and (packed or any(out.iterdir())):
        raise RecordingError(f"{out}: already exists; choose another path or pass overwrite")
    staging = Path(tempfile.mkdtemp(prefix="scanfuse-rec-", dir=out.parent if packed else None))
    try:
        stamps, poses, count = _record_depth(frames, staging / DEPTH_STREAM, calibration, manifest, progress)
        calibration.eepromToJsonFile(str(staging / CALIBRATION))
        if poses and len(poses) == count:
            (staging / POSES).write_text(format_tum_trajectory(stamps, poses))
        final = Manifest(**{**manifest.__dict__, "frame_count": count})
        (staging / MANIFEST).write_text(final.to_json())
        for name, data in (extra_files or {}).items():
            (staging / name).write_bytes(data)
        with open(staging / DEPTH_STREAM, "rb") as fh:
            written = sum(1 for _ in _iter_img_frames(fh, str(staging / DEPTH_STREAM)))
        if written != count:
            raise RecordingError(f"{out}: RecordMessage wrote {written} of {count} frames")
        if packed:
            with tarfile.open(out, "w") as tar:
                for part in sorted(staging.iterdir()):
                    tar.add(part, arcname=part.name)
        else:
            out.mkdir(parents=True, exist_ok=True)
            for part in staging.iterdir():
                shutil.move(str(part), out / part.name)
        return count
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def is_recording(path: str | Path) -> bool:
    """Whether ``path`` is a scanfuse recording folder (it holds the depth stream)."""
    return (Path(path) / DEPTH_STREAM).is_file()


def relocate_recording(source: str | Path, out: str | Path, transform: ArrayLike, *, link: bool = True) -> Path:
    """A copy of a recording folder whose poses are ``transform`` (4x4, rigid, world_new <- world) applied to
    its own: the same frames seen from another place, e.g. copies of one recording spread over a site for a
    scale-out benchmark. The streams are symbolic links (``link``) or copies; poses.txt is rewritten."""
    source, out = Path(source), Path(out)
    if not is_recording(source):
        raise RecordingError(f"{source}: not a recording folder (no {DEPTH_STREAM})")
    if not (source / POSES).is_file():
        raise RecordingError(f"{source}: has no {POSES} to move")
    matrix = check_rigid(transform, "transform")
    if out.exists() and any(out.iterdir()):
        raise RecordingError(f"{out}: already exists and is not empty")
    stamps, poses = read_tum_trajectory((source / POSES).read_text(), f"{source}/{POSES}", error=RecordingError)
    out.mkdir(parents=True, exist_ok=True)
    for part in sorted(source.iterdir()):
        if part.name == POSES or not part.is_file():
            continue
        if link:
            (out / part.name).symlink_to(part.resolve())
        else:
            shutil.copy2(part, out / part.name)
    (out / POSES).write_text(format_tum_trajectory(stamps, [matrix @ pose for pose in poses]))
    return out


def _record_depth(
    frames: Iterable[DepthFrame],
    path: Path,
    calibration: Any,
    manifest: Manifest,
    progress: Callable[[int], None] | None,
) -> tuple[list[float], list[FloatArray], int]:
    import depthai as dai

    from ingest.depthai_io import make_imgframe

    stamps: list[float] = []
    poses: list[FloatArray] = []
    count = 0
    shape: tuple[int, int] | None = None
    with dai.Pipeline(False) as pipeline:
        recorder = pipeline.create(dai.node.RecordMessage)
        recorder.setRecordFile(path)
        queue = recorder.input.createInputQueue(maxSize=4, blocking=True)
        pipeline.start()
        for frame in frames:
            if not isinstance(frame, DepthFrame):
                raise RecordingError(f"only depth frames can be recorded, got {type(frame).__name__}")
            if shape is not None and frame.shape != shape:
                raise RecordingError(f"frame #{frame.seq} is {frame.shape}, earlier frames were {shape}")
            shape = frame.shape
            raw = metres_to_depth_units(frame.depth, metres_per_unit=manifest.depth_unit_m)
            queue.send(
                make_imgframe(
                    raw, K=frame.K, timestamp=frame.timestamp, seq=frame.seq, socket=dai.CameraBoardSocket.CAM_A
                )
            )
            stamps.append(frame.timestamp)
            if frame.pose is not None:
                poses.append(frame.pose)
            count += 1
            if progress is not None:
                progress(count)
        if count == 0:
            raise RecordingError("no frames to record")
        # RecordMessage has no flush: a message type it does not record makes it stop the pipeline, which it
        # does only after writing everything queued before it. Its log line for that is expected and silenced.
        recorder.setLogLevel(dai.LogLevel.OFF)
        queue.send(dai.Buffer())
        deadline = time.monotonic() + 30.0 + count * 0.05
        while pipeline.isRunning():
            if time.monotonic() > deadline:
                raise RecordingError(f"{path}: DepthAI's RecordMessage did not finish writing")
            time.sleep(0.01)
    return stamps, poses, count


def convert_dataset(
    dataset: str | Path,
    out: str | Path,
    *,
    layout: str | None = None,
    every: int = 1,
    limit: int | None = None,
    provenance: str | None = None,
    overwrite: bool = False,
    progress: Callable[[int], None] | None = None,
) -> int:
    """Convert a pinhole-camera dataset folder into a recording written by DepthAI's RecordMessage."""
    from ingest.depthai_io import calibration_for_intrinsics
    from ingest.sources import open_source

    options: dict[str, Any] = {"path": dataset, "every": every}
    if layout is not None:
        options["layout"] = layout
    if limit is not None:
        options["limit"] = limit
    frames = iter(open_source("dataset", **options))
    first = next(frames, None)
    if first is None:
        raise RecordingError(f"{dataset}: the dataset has no frames to convert")
    if not isinstance(first, DepthFrame):
        raise RecordingError(
            f"{dataset}: this dataset holds point sets from a scanner that is not a pinhole camera; "
            "they cannot be stored as depth frames"
        )
    height, width = first.shape
    calibration = calibration_for_intrinsics(K=first.K, width=width, height=height, board=first.sensor_id)
    manifest = Manifest(
        sensor_id=first.sensor_id,
        noise=first.noise.to_dict(),
        provenance=provenance or f"converted by scanfuse convert from {Path(dataset).name}",
    )

    def all_frames() -> Iterator[DepthFrame]:
        yield first
        for frame in frames:
            if not isinstance(frame, DepthFrame):
                raise RecordingError(f"{dataset}: mixed frame kinds in one dataset")
            yield frame

    return write_recording(
        all_frames(), out, calibration=calibration, manifest=manifest, progress=progress, overwrite=overwrite
    )
