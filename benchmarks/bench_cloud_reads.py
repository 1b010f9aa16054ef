"""Cloud downloads: what ``GET /sessions/{id}/cloud?format=json`` costs a real `scanfuse serve`, and 48 viewers.

    .venv/bin/python benchmarks/bench_cloud_reads.py [--frames 5] [--repeats 5] [--seconds 20]

A push session fuses the first ``--frames`` frames of the shipped recording (1 cm cells). Reported, medians of
``--repeats``: rendering the whole cloud as JSON in this process the way the route did before (a pydantic
``CloudJson`` validated from lists) and the way it does now (plain lists to ``pydantic_core.to_json``); over
HTTP, the first download after a frame was fused (a rendering) and a repeated one of the unchanged cloud (the
kept rendering). Then 48 viewers download the whole cloud in a loop for ``--seconds`` from a process of their
own, while this one times ``/health`` every second: downloads per second and /health's median and worst.
"""

from __future__ import annotations

import argparse
import datetime
import json
import statistics
import subprocess
import sys
import time
from typing import Any

import numpy as np
from _machine import machine  # run as a script: benchmarks/ is on sys.path
from _server import scanfuse_server
from bench_service import encoded_frames, request

from service.api.routes.cloud import render_cloud
from service.api.schemas import CloudJson
from service.pipeline import ScanSession, replay

TOKEN = "bench-token-0001"
VIEWERS = """
import json, sys, threading, time, urllib.request
url, token, seconds = sys.argv[1], sys.argv[2], float(sys.argv[3])
end, done, errors = time.monotonic() + seconds, [], []
def view():
    while time.monotonic() < end:
        try:
            request = urllib.request.Request(url, headers={"Authorization": f"Bearer {token}"})
            with urllib.request.urlopen(request, timeout=120) as response:
                response.read()
            done.append(1)
        except OSError as exc:
            errors.append(repr(exc))
threads = [threading.Thread(target=view) for _ in range(48)]
for thread in threads:
    thread.start()
for thread in threads:
    thread.join()
print(json.dumps({"downloads": len(done), "errors": len(errors)}))
"""


def validated_json(snapshot: Any) -> bytes:
    """The route's rendering before: a CloudJson model validated from the lists, then dumped."""
    return (
        CloudJson(
            cells=len(snapshot),
            step=1,
            positions=np.round(snapshot.positions, 5).tolist(),
            normals=np.round(snapshot.normals.astype(np.float64), 4).tolist(),
            confidence=np.round(snapshot.confidence.astype(np.float64), 4).tolist(),
            count=snapshot.count.tolist(),
        )
        .model_dump_json()
        .encode()
    )


def timed(work: Any) -> tuple[float, Any]:
    start = time.perf_counter()
    result = work()
    return time.perf_counter() - start, result


def in_process(frames: int, repeats: int) -> dict[str, float]:
    from ingest import open_source
    from ingest.sample_data import DEFAULT_RECORDING, sample_path

    session = ScanSession()
    replay(list(open_source("recording", path=sample_path(DEFAULT_RECORDING)))[:frames], session)
    snapshot = session.cloud.snapshot()
    before, now = [], []
    for _ in range(repeats):  # alternating, so that a change of load hits both alike
        seconds, old = timed(lambda: validated_json(snapshot))
        before.append(seconds)
        seconds, new = timed(lambda: render_cloud(snapshot, "json", 1)[0])
        now.append(seconds)
        if old != new:
            sys.exit("bench_cloud_reads: the two renderings differ")
    return {
        "cells": len(snapshot),
        "bytes": len(new),
        "before": statistics.median(before),
        "now": statistics.median(now),
    }


def wait_fused(base: str, session: str, count: int) -> None:
    deadline = time.monotonic() + 300
    while request("GET", f"{base}/sessions/{session}", TOKEN)[1]["frames_integrated"] < count:
        if time.monotonic() > deadline:
            sys.exit("bench_cloud_reads: frames were not fused in 5 minutes")
        time.sleep(0.1)


def over_http(frames: int, repeats: int, seconds: float) -> dict[str, float]:
    encoded = encoded_frames("png")
    env = {"SCANFUSE_TOKENS": f"bench={TOKEN}"}
    with scanfuse_server(env, name="bench_cloud_reads") as base:
        created = request("POST", f"{base}/sessions", TOKEN, json.dumps({"source": {"kind": "push"}}).encode(),
                          "application/json")[1]  # fmt: skip
        session = created["id"]
        cloud = f"{base}/sessions/{session}/cloud?format=json&max_points=5000000"
        first, again = [], []
        for number, (body, query, content_type) in enumerate(encoded[: frames + repeats], start=1):
            request("POST", f"{base}/sessions/{session}/frames?{query}", TOKEN, body, content_type)
            wait_fused(base, session, number)
            if number > frames:
                first.append(timed(lambda: request("GET", cloud, TOKEN))[0])
                again.append(timed(lambda: request("GET", cloud, TOKEN))[0])
        viewers = subprocess.Popen([sys.executable, "-c", VIEWERS, cloud, TOKEN, str(seconds)],
                                   stdout=subprocess.PIPE, text=True)  # fmt: skip
        health = []
        while viewers.poll() is None:
            time.sleep(1.0)
            health.append(timed(lambda: request("GET", f"{base}/health", TOKEN))[0])
        viewed = json.loads(viewers.communicate()[0])
    return {
        "first": statistics.median(first),
        "again": statistics.median(again),
        "per_s": viewed["downloads"] / seconds,
        "errors": viewed["errors"],
        "health_p50": statistics.median(health),
        "health_max": max(health),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seconds", type=float, default=20.0)
    args = parser.parse_args()
    local = in_process(args.frames, args.repeats)
    http = over_http(args.frames, args.repeats, args.seconds)
    print(f"Machine: {machine()}; {datetime.date.today().isoformat()}; the first {args.frames} frames of the "
          f"shipped recording at 1 cm ({local['cells']:,} cells, {local['bytes'] / 1e6:.1f} MB of JSON); medians "
          f"of {args.repeats}.\n")  # fmt: skip
    print("| measured | before (validated model) | now | ratio before/now |")
    print("| --- | --- | --- | --- |")
    ratio = local["before"] / local["now"]
    print(f"| rendering the whole cloud as JSON, in process | {local['before']:.3f} s | {local['now']:.3f} s | "
          f"{ratio:.2f} |")  # fmt: skip
    print(f"| GET after a frame was fused (renders; client parse included) | | {http['first']:.3f} s | |")
    print(f"| GET of the unchanged cloud (the kept rendering; client parse included) | | {http['again']:.3f} s | "
          f"{http['first'] / http['again']:.1f} (first / again) |")  # fmt: skip
    print(f"| 48 viewers for {args.seconds:g} s: whole-cloud downloads per second (read, not parsed) | | "
          f"{http['per_s']:.1f} ({http['errors']} errors) | |")  # fmt: skip
    print(f"| /health meanwhile, median / worst | | {http['health_p50']:.3f} / {http['health_max']:.3f} s | |")


if __name__ == "__main__":
    main()
