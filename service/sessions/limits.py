"""What one station may hold on the server: the per-station and per-session quotas and their accounting.

A refusal names its setting. A quota that frees up by itself (frames waiting for fusion) is a ``StationBusy``
(429, retry); one that only the station can free (a full session, the station's disk share) is a
``QuotaExceeded`` (403: stop sending, start a new session or delete old ones). Other stations never notice.
"""

from __future__ import annotations

import threading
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
    max_shed_stride: int = 4

    def __post_init__(self) -> None:
        names = ("max_cells_per_session", "station_queued_frame_bytes", "station_disk_bytes", "max_source_passes")
        for name in (*names, "max_shed_stride"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if not self.reconnect_timeout_s > 0:
            raise ValueError(f"reconnect_timeout_s must be positive, got {self.reconnect_timeout_s}")


def shed_stride(waiting: int, queue_size: int, *, base: int, most: int) -> int:
    """The pixel stride a pushed frame is fused at while ``waiting`` frames (of at most ``queue_size``) wait for
    fusion: the session's ``base`` stride while none waits, twice it while fewer than a quarter of the queue wait,
    four times from a quarter on (a 4x stride is ~1/16 of the work), never more than ``most`` (nor less than base).
    A frame waits for those ahead of it: at 30 frames/s, a queue that fills before the stride coarsens costs its
    depth times 33 ms of latency (a frame at stride 1 takes ~60 ms on 640x480 at 1 cm, at stride 4 ~6 ms)."""
    factor = 1 if waiting == 0 else 2 if 4 * waiting < queue_size else 4
    return max(base, min(base * factor, most))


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
