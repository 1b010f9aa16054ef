"""The server's Prometheus metrics, per station: frame counters, queue depths, live clients, latency."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

from prometheus_client import CollectorRegistry, Histogram, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.registry import Collector

from service.live.hub import LiveHubs
from service.pipeline import TRACKING_STATES
from service.sessions import Session, SessionManager

SESSION_STATES = ("running", "reconnecting", "stopping", "stopped", "failed")


class ServerMetrics:
    """Prometheus metrics of one app; a scrape shows the calling station's sessions only.

    Counters and gauges are read from the sessions at scrape time; the latency histogram is fed by a frame
    listener per session. Nothing is registered in prometheus_client's global registry, so several apps in
    one process (tests) do not clash.
    """

    def __init__(self, manager: SessionManager, hubs: LiveHubs) -> None:
        self.manager = manager
        self.hubs = hubs
        self.latency = Histogram(
            "scanfuse_frame_latency_seconds",
            "Time from a frame's push (or read, for sources) to its fusion, accepted frames only",
            labelnames=("station",),
            registry=None,
        )

    def watch(self, session: Session) -> None:
        """Observe a new session's frames (a source session may fuse its first frames before this)."""
        child = self.latency.labels(station=session.station)

        def observe(event: dict[str, Any]) -> None:
            if event.get("accepted"):
                child.observe(float(event["latency_s"]))

        session.listeners.append(observe)

    def exposition(self, station: str) -> bytes:
        """The Prometheus text exposition of ``station``'s sessions."""
        registry = CollectorRegistry()
        registry.register(_StationCollector(self, station))
        return generate_latest(registry)


class _StationCollector(Collector):
    def __init__(self, metrics: ServerMetrics, station: str) -> None:
        self.metrics = metrics
        self.station = station

    def collect(self) -> Iterable[Metric]:
        sessions = self.metrics.manager.list(station=self.station)
        labels = ["station", "session"]
        per_session: list[tuple[CounterMetricFamily | GaugeMetricFamily, Callable[[Session], float]]] = [
            (
                CounterMetricFamily("scanfuse_frames_received", "Frames received (pushed or read)", labels=labels),
                lambda s: s.frames_received,
            ),
            (
                CounterMetricFamily("scanfuse_frames_integrated", "Frames fused into the cloud", labels=labels),
                lambda s: s.scan.summary.frames - s.scan.summary.frames_rejected,
            ),
            (
                CounterMetricFamily("scanfuse_frames_rejected", "Frames rejected by fusion", labels=labels),
                lambda s: s.scan.summary.frames_rejected,
            ),
            (
                CounterMetricFamily("scanfuse_points_fused", "Points of the fused frames", labels=labels),
                lambda s: s.scan.summary.points,
            ),
            (
                GaugeMetricFamily("scanfuse_queue_depth", "Frames waiting for fusion", labels=labels),
                lambda s: s.queue_depth,
            ),
            (
                GaugeMetricFamily("scanfuse_live_clients", "Clients of the live WebSocket", labels=labels),
                lambda s: self.metrics.hubs.clients(s.id),
            ),
        ]
        for family, value in per_session:
            for session in sessions:
                family.add_metric([self.station, session.id], float(value(session)))
            yield family
        states = GaugeMetricFamily("scanfuse_sessions", "Sessions by state", labels=["station", "state"])
        for state in SESSION_STATES:
            states.add_metric([self.station, state], float(sum(s.state == state for s in sessions)))
        yield states
        tracking = GaugeMetricFamily(
            "scanfuse_tracking", "1 for a session's tracking state (frames without poses)", labels=[*labels, "state"]
        )
        for session in sessions:
            if session.scan.tracking is not None:
                for name in TRACKING_STATES:
                    tracking.add_metric([self.station, session.id, name], float(session.scan.tracking == name))
        yield tracking
        for metric in self.metrics.latency.collect():
            metric.samples = [s for s in metric.samples if s.labels.get("station") == self.station]
            yield metric
