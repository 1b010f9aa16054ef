"""Live session updates over WebSocket and the server's Prometheus metrics.

``WS /sessions/{id}/live`` (token in the ``Authorization: Bearer`` header, or for browsers, which cannot set
headers on a WebSocket, a subprotocol ``scanfuse.token.<base64url>`` offered with ``scanfuse``; ``?token=`` is
still accepted). The server sends JSON text messages:

- ``{"type": "hello", "session", "state", "frames_integrated", "frames_rejected", "points", "queue_depth",
  "tracking", "ack", "regions_limit"}`` once, when subscribed: frames fused from then on are reported.
- ``{"type": "frame", "seq", "accepted", "reason", "latency_s", "frames_integrated", "frames_rejected",
  "points", "queue_depth", "stride", "tracking", "pose_sigma_m", "pose_sigma_deg", "mean_confidence", "coverage",
  "cells", "mean_confidence_se", "stale_frames", "refresh_stale_frames"}`` after a frame is fused (or
  rejected). stride: the pixel stride it was fused at (coarser than the session's while fusion falls behind:
  shedding resolution before refusing frames). tracking: for frames without poses, "tracking", "lost" or
  "relocalizing" after this frame (the session status's ``tracking``), else null; pose_sigma_m / _deg: the
  largest translation (m) and rotation (degrees) sigma of a tracked frame's pose covariance, else null.
  mean_confidence, coverage and cells are the latest statistics (the "stats" message's; null before the first
  computation). While frames come they are computed after a frame is fused and before its message, at most every
  0.15 s (``stats_interval_s``), so no frame's message carries them as of a frame told more than that (and one
  computation) before it, on the server's clock. mean_confidence_se: its standard error while
  it is an estimate (the stats' ``estimate``), else null; stale_frames: how many frames they lag this one (0 in
  the message of a frame they were computed after); refresh_stale_frames: how many frames the cells' own
  statistics lag this one (the "stats" message's, below).
- ``{"type": "stats", "mean_confidence", "coverage", "cells", "frames_integrated", "stale_frames",
  "refresh_stale_frames", "estimate"}`` when fresh statistics were computed after the last frame message (so the
  final values arrive too). coverage: the share of cells at or above the regions' confidence threshold. cells:
  all of the cloud's. refresh_stale_frames: how many frames the cells' own statistics (C_i, lambda_i: the
  cloud, maps and regions) lag; while frames keep coming they are refreshed on a thread of their own at most
  every 0.5 s, and once none came for a second they are brought up to date and told once more. While they lag,
  mean_confidence and coverage are estimates for the cloud as it is, from the cells of a random sample of its
  4x4x4 blocks whose statistics are computed afresh (``FusedCloud.estimate_confidence``), and ``estimate`` is
  ``{"sampled_cells", "mean_confidence_se", "coverage_se"}`` (standard errors); otherwise ``estimate`` is null
  and they are exact over the cells refreshed. stale_frames: how many frames the values lag (0 for a fresh
  estimate).
- ``{"type": "regions", "new": [region...], "changed": [region...], "resolved": [id...], "frames_integrated"}``
  when the best ``regions`` (default 50) low-confidence regions changed; computed at most every
  ``regions_interval_s`` (1 s) and at least three times the query's own time apart. Regions are diffed by
  their stable ids against what this client was last told: new = ids it has not been told of, changed = same
  id with another cell count or mean confidence, resolved = ids gone from the list (resolved, merged, or
  outranked beyond ``regions``).
- ``{"type": "end", "state", "error"}`` when the session has stopped, failed or been deleted and everything
  was reported; the server then closes with 1000.

A client that reads slowly gets the newest state, never a backlog the server keeps: each connection holds
one "dirty" flag and builds its next message from the session's latest state when it can send. Without
``?ack=1`` the server sends as soon as the socket takes data, so up to the OS socket buffers (on loopback
hundreds of kilobytes) can still fill with older messages; with ``?ack=1`` it keeps at most one update
unacknowledged: after each update it waits for any text message from the client (e.g. ``"ack"``), and
what happened meanwhile is merged into the next update. Browsers (whose WebSocket API has no backpressure)
should use ``ack=1`` when they render slower than frames arrive.

Close codes: 1008 missing or unknown token; 4404 no such session or another station's (like HTTP 404);
4422 a bad query parameter; 1000 the session ended. The socket is accepted before these checks so that
browsers, which never see a refused handshake's status, get the code and reason.
"""

from service.live.hub import LiveHub, LiveHubs, Subscriber
from service.live.metrics import ServerMetrics
from service.live.protocol import (
    CLOSE_BAD_REQUEST,
    CLOSE_NORMAL,
    CLOSE_NOT_FOUND,
    CLOSE_POLICY,
    LiveOptions,
    LiveRequestError,
    LiveView,
    close_reason,
)
from service.live.stream import stream

__all__ = [
    "CLOSE_BAD_REQUEST",
    "CLOSE_NORMAL",
    "CLOSE_NOT_FOUND",
    "CLOSE_POLICY",
    "LiveHub",
    "LiveHubs",
    "LiveOptions",
    "LiveRequestError",
    "LiveView",
    "ServerMetrics",
    "Subscriber",
    "close_reason",
    "stream",
]
