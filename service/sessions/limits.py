"""What one station may hold on the server: the per-station and per-session quotas and their accounting.

A refusal names its setting. A quota that frees up by itself (frames waiting for fusion) is a ``StationBusy``
(429, retry); one that only the station can free (a full session, the station's disk share) is a
``QuotaExceeded`` (403: stop sending, start a new session or delete old ones). Other stations never notice.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from ingest import DepthFrame


class QuotaExceeded(RuntimeError):
    """A station's quota is used up and only the station can free it; the message names the setting."""


class StationBusy(RuntimeError):
    """The station's frames waiting for fusion fill its share: retry once fusion has caught up."""


@dataclass(frozen=True)
class SessionLimits:
    """The quotas of ``service.settings.ServerSettings`` that sessions enforce (see there for their meaning)."""

    max_cells_per_session: int = 4_000_000
    station_queued_frame_bytes: int = 256 * 2**20
    station_disk_bytes: int = 20 * 2**30
    max_source_passes: int = 100
    reconnect_timeout_s: float = 300.0
    max_shed_stride: int = 8
    shed_latency_s: float = 0.1
    shed_idle_latency_s: float = 0.2
    shed_frame_share: float = 1.0

    def __post_init__(self) -> None:
        names = ("max_cells_per_session", "station_queued_frame_bytes", "station_disk_bytes", "max_source_passes")
        for name in (*names, "max_shed_stride"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        for name in ("reconnect_timeout_s", "shed_latency_s", "shed_idle_latency_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if not self.shed_frame_share >= 0:
            raise ValueError(f"shed_frame_share must be 0 (off) or positive, got {self.shed_frame_share}")


def shed_stride(
    waiting: int,
    queue_size: int,
    *,
    base: int,
    most: int,
    fusing: bool = False,
    backlog_s: float = 0.0,
    seconds: Mapping[int, float] | None = None,
    latency_s: float = math.inf,
    idle_latency_s: float = math.inf,
    frame_budget_s: float = math.inf,
) -> int:
    """The pixel stride a pushed frame is fused at while ``waiting`` frames (of at most ``queue_size``) wait for
    fusion: the session's ``base`` stride while none waits, twice it while fewer than a quarter of the queue wait,
    four times from a quarter on (a 4x stride is ~1/16 of the work), never more than ``most`` (nor less than base).

    With ``seconds`` (stride -> how long this session's recent frames took to fuse at it) and ``backlog_s`` (how
    long the frames ahead of this one, waiting or being fused (``fusing``), are expected to take still, from those
    times): the finest of those strides, no finer than the above, at which the frame is expected to be fused within
    ``latency_s`` from now (strides of ``base`` times a power of two, up to ``most``); the coarsest when none is. A
    frame with nothing ahead of it is fused at ``base`` unless that is expected to take longer than
    ``idle_latency_s``: then at the finest stride within it. The worker is idle, but the cores are not (other
    sessions fusing, live views): a frame that takes 0.3-0.4 s at full resolution there holds up the ten after it.
    Whatever waits, a frame is fused no finer than the finest stride expected to take at most ``frame_budget_s``
    (the share of the interval its camera's frames come at: a session that fuses slower than its camera falls
    behind, and a station that keeps few frames in the server's hands drops the rest before the queue shows it).

    A frame waits for those ahead of it: at 30 frames/s, one fused at stride 1 (~70 ms on 640x480 at 1 cm alone,
    100-170 ms beside a live view) holds up the next three to five, which the queue alone would fuse at stride 1
    and 2 as well."""
    factor = 1 if waiting == 0 else 2 if 4 * waiting < queue_size else 4
    stride = max(base, min(base * factor, most))
    if not seconds:
        return stride
    if waiting == 0 and not fusing:
        backlog_s, latency_s = 0.0, idle_latency_s
    factors = [2**i for i in range(max(1, most // base).bit_length() + 1)]  # 1, 2, 4, ... past most // base
    strides = sorted({max(base, min(base * f, most)) for f in factors})
    keeping_up = next((s for s in strides if expected_seconds(s, seconds) <= frame_budget_s), strides[-1])
    candidates = [c for c in strides if c >= max(stride, keeping_up)]
    for candidate in candidates:
        if backlog_s + expected_seconds(candidate, seconds) <= latency_s:
            return candidate
    return candidates[-1]


def expected_seconds(stride: int, seconds: Mapping[int, float]) -> float:
    """How long a frame at ``stride`` is expected to take to fuse, from ``seconds`` (stride -> recent frames'
    time): its own figure, else the nearest stride's scaled by the pixels (1 / stride^2); 0 with none."""
    if stride in seconds:
        return float(seconds[stride])
    if not seconds:
        return 0.0
    known = min(seconds, key=lambda k: abs(math.log(k / stride)))
    return float(seconds[known]) * (known / stride) ** 2


def frame_bytes(frame: DepthFrame) -> int:
    """Memory a decoded frame holds while it waits for fusion (its depth image and confidence map)."""
    return int(frame.depth.nbytes) + (0 if frame.confidence is None else int(frame.confidence.nbytes))


class StationLoad:
    """Bytes of decoded frames each station has waiting for fusion, over all its sessions."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self._lock = threading.Lock()
        self._queued: dict[str, int] = {}

    def reserve(self, station: str, nbytes: int) -> None:
        """Count ``nbytes`` more for ``station``: QuotaExceeded for a frame larger than the whole share,
        StationBusy for one that does not fit beside the frames already waiting (nothing counted then)."""
        if nbytes > self.limit:
            raise QuotaExceeded(
                f"a decoded frame of {nbytes} bytes is larger than a station's share of frames waiting for fusion, "
                f"{self.limit} bytes (SCANFUSE_SERVER__STATION_QUEUED_FRAME_BYTES): send smaller frames"
            )
        with self._lock:
            queued = self._queued.get(station, 0)
            if queued + nbytes > self.limit:
                raise StationBusy(
                    f"this station has {queued} bytes of frames waiting for fusion; with this frame's {nbytes} that "
                    f"is over {self.limit} (SCANFUSE_SERVER__STATION_QUEUED_FRAME_BYTES): retry later"
                )
            self._queued[station] = queued + nbytes

    def release(self, station: str, nbytes: int) -> None:
        with self._lock:
            left = self._queued.get(station, 0) - nbytes
            if left > 0:
                self._queued[station] = left
            else:
                self._queued.pop(station, None)

    def queued(self, station: str) -> int:
        with self._lock:
            return self._queued.get(station, 0)


def folder_bytes(folder: Path) -> int:
    """Bytes of the files under ``folder`` (0 when it does not exist; links not followed); read once, not per
    frame."""
    return sum(path.stat().st_size for path in folder.rglob("*") if path.is_file() and not path.is_symlink())
