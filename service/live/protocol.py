"""The live socket's protocol: close codes, query options, and what one client is told next.

The messages and close codes are described in :mod:`service.live`.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from fusion import Region
from service.outputs import region_to_dict

CLOSE_NORMAL = 1000
CLOSE_POLICY = 1008  # missing or unknown token
CLOSE_NOT_FOUND = 4404  # no such session, or another station's
CLOSE_BAD_REQUEST = 4422  # a bad query parameter
ENDED_STATES = ("stopped", "failed", "deleted")


class LiveRequestError(ValueError):
    """A bad query parameter of the live socket (closed with 4422)."""


def close_reason(text: str) -> str:
    """``text`` cut to fit a close frame (at most 123 bytes of UTF-8)."""
    return text.encode()[:123].decode(errors="ignore")


@dataclass(frozen=True)
class LiveOptions:
    """What one client asked for: acknowledged delivery, and how many regions to track."""

    ack: bool = False
    regions_limit: int = 50

    @classmethod
    def from_query(cls, query: Mapping[str, str]) -> LiveOptions:
        """Parse ``ack`` (0/1/true/false) and ``regions`` (0..10000, 0: no region messages)."""
        text = query.get("ack", "0").strip().lower()
        if text not in ("0", "1", "true", "false", "yes", "no"):
            raise LiveRequestError(f"ack must be 0, 1, true or false, got {text!r}")
        raw = query.get("regions", "50")
        try:
            limit = int(raw)
        except ValueError:
            raise LiveRequestError(f"regions must be an integer in 0..10000, got {raw!r}") from None
        if not 0 <= limit <= 10_000:
            raise LiveRequestError(f"regions must be an integer in 0..10000, got {limit}")
        return cls(ack=text in ("1", "true", "yes"), regions_limit=limit)


@dataclass(frozen=True)
class HubState:
    """The latest live state of a session; versions count updates so a client knows what it has seen."""

    frame: dict[str, Any] | None
    frame_version: int
    stats: dict[str, Any] | None
    stats_version: int
    regions: tuple[Region, ...]
    regions_frames: int
    regions_version: int
    ended: tuple[str, str] | None
    best_view: dict[str, Any] | None = None  # the best next view (``view_to_dict``, with frames_integrated)
    best_view_version: int = 0


class LiveView:
    """What one client has been told; builds its next message from the latest state (None: up to date)."""

    def __init__(self, *, frame_version: int, regions_limit: int) -> None:
        self.frame_version = frame_version
        self.stats_version = 0
        self.regions_version = 0
        self.best_view_version = 0
        self.regions_limit = regions_limit
        self.known: dict[int, tuple[int, float]] = {}
        self.ended = False

    def next_message(self, state: HubState) -> dict[str, Any] | None:
        if state.frame is not None and state.frame_version > self.frame_version:
            self.frame_version = state.frame_version
            self.stats_version = state.stats_version
            return frame_message(state.frame, state.stats)
        if state.stats is not None and state.stats_version > self.stats_version:
            self.stats_version = state.stats_version
            return {"type": "stats", **state.stats}
        if self.regions_limit and state.regions_version > self.regions_version:
            self.regions_version = state.regions_version
            message = self._regions_diff(state.regions[: self.regions_limit], state.regions_frames)
            if message is not None:
                return message
        if self.regions_limit and state.best_view is not None and state.best_view_version > self.best_view_version:
            self.best_view_version = state.best_view_version
            return {"type": "next_view", **state.best_view}
        if state.ended is not None and not self.ended:
            self.ended = True
            return {"type": "end", "state": state.ended[0], "error": state.ended[1]}
        return None

    def _regions_diff(self, regions: Iterable[Region], frames: int) -> dict[str, Any] | None:
        current = {r.id: r for r in regions}
        marks = {i: (r.cell_count, round(float(r.mean_confidence), 4)) for i, r in current.items()}
        new = [region_to_dict(r) for i, r in current.items() if i not in self.known]
        changed = [region_to_dict(r) for i, r in current.items() if i in self.known and self.known[i] != marks[i]]
        resolved = sorted(i for i in self.known if i not in current)
        self.known = marks
        if not (new or changed or resolved):
            return None
        return {"type": "regions", "new": new, "changed": changed, "resolved": resolved, "frames_integrated": frames}


def frame_message(event: Mapping[str, Any], stats: Mapping[str, Any] | None) -> dict[str, Any]:
    """The "frame" message of a session's frame event with the latest statistics."""
    return {
        "type": "frame",
        "seq": event["seq"],
        "accepted": event["accepted"],
        "reason": event["reason"],
        "latency_s": round(float(event["latency_s"]), 6),
        "frames_integrated": event["frames_integrated"],
        "frames_rejected": event["frames_rejected"],
        "points": event["points"],
        "queue_depth": event["queue_depth"],
        "stride": event.get("stride"),
        "tracking": event.get("tracking"),
        "pose_sigma_m": event.get("pose_sigma_m"),
        "pose_sigma_deg": event.get("pose_sigma_deg"),
        "mean_confidence": None if stats is None else stats["mean_confidence"],
        "coverage": None if stats is None else stats["coverage"],
        "cells": None if stats is None else stats["cells"],
        # the standard error of mean_confidence while it is a live estimate (the stats' "estimate"), else null
        "mean_confidence_se": None
        if not (stats and stats.get("estimate"))
        else stats["estimate"]["mean_confidence_se"],
        # how many frames those figures lag this one: they are current as of the stats' frames less their stale ones
        "stale_frames": None if stats is None else _behind(event, stats, "stale_frames"),
        # how many frames the cells' own statistics (cloud, maps, regions) lag this one
        "refresh_stale_frames": None if stats is None else _behind(event, stats, "refresh_stale_frames"),
    }


def _behind(event: Mapping[str, Any], stats: Mapping[str, Any], key: str) -> int:
    """How many frames ``stats[key]`` (frames behind the stats' own ``frames_integrated``) is behind ``event``."""
    return max(0, int(event["frames_integrated"]) - int(stats["frames_integrated"]) + int(stats[key]))
