"""Push benchmark: stations push 640x480 frames at 30 fps over loopback to a real `scanfuse serve`.

    .venv/bin/python benchmarks/bench_service.py [--seconds 60] [--stations 1 2 4]

Each station has its own push session and a WebSocket client on /sessions/{id}/live. Reported per run:
frames acknowledged (202) per second, refused (429: fusion behind), push -> live-message latency (p50, p99,
client clock, accepted frames), and acknowledged frames lost (acknowledged but never integrated; must be 0).
Frames: the shipped 7-Scenes recording as 16-bit PNG with its poses, cycled.
"""

from __future__ import annotations

import argparse
import datetime
import io
import json
import threading
import time
import urllib.error
import urllib.request
from typing import Any

import numpy as np
from _machine import machine  # run as a script: benchmarks/ is on sys.path
from _server import scanfuse_server
from PIL import Image
from websockets.sync.client import connect

from ingest import open_source
from ingest.sample_data import DEFAULT_RECORDING, sample_path


def request(
    method: str, url: str, token: str, body: bytes | None = None, content_type: str | None = None
) -> tuple[int, Any]:
    headers = {"Authorization": f"Bearer {token}"}
    if content_type:
        headers["Content-Type"] = content_type
    req = urllib.request.Request(url, data=body, method=method, headers=headers)
    try:
        with urllib.request.urlopen(req, timeout=60) as response:
            return response.status, json.loads(response.read() or b"null")
    except urllib.error.HTTPError as error:
        return error.code, None


def encoded_frames() -> list[tuple[bytes, str]]:
    out = []
    for frame in open_source("recording", path=sample_path(DEFAULT_RECORDING)):
        raw = np.where(np.isfinite(frame.depth), np.round(frame.depth * 1000), 65535).astype(np.uint16)
        buffer = io.BytesIO()
        Image.fromarray(raw).save(buffer, format="PNG")
        K = frame.K
        pose = ",".join(f"{v:.9g}" for v in frame.pose.ravel())  # type: ignore[union-attr]
        out.append((buffer.getvalue(), f"fx={K[0, 0]}&fy={K[1, 1]}&cx={K[0, 2]}&cy={K[1, 2]}&pose={pose}"))
    return out


def station_run(base: str, token: str, frames: list[tuple[bytes, str]], seconds: float, result: dict[str, Any]) -> None:
    status, created = request(
        "POST", f"{base}/sessions", token, json.dumps({"source": {"kind": "push"}}).encode(), "application/json"
    )
    session = created["id"]
    sent: dict[int, float] = {}
    latencies: list[float] = []
    done = threading.Event()

    def listen() -> None:
        with connect(f"{base.replace('http', 'ws')}/sessions/{session}/live?token={token}") as ws:
            while not done.is_set():
                try:
                    message = json.loads(ws.recv(timeout=0.5))
                except TimeoutError:
                    continue
                if message.get("type") == "frame" and message.get("accepted") and message["seq"] in sent:
                    latencies.append(time.monotonic() - sent[message["seq"]])

    listener = threading.Thread(target=listen, daemon=True)
    listener.start()
    time.sleep(0.5)
    acked = refused = other = 0
    start = time.monotonic()
    seq = 0
    while time.monotonic() - start < seconds:
        due = start + seq / 30.0
        if due > time.monotonic():
            time.sleep(due - time.monotonic())
        body, query = frames[seq % len(frames)]
        sent[seq] = time.monotonic()
        status, _ = request(
            "POST",
            f"{base}/sessions/{session}/frames?{query}&seq={seq}&timestamp={seq / 30:.6f}",
            token,
            body,
            "image/png",
        )
        if status == 202:
            acked += 1
        elif status == 429:
            refused += 1
            del sent[seq]
        else:
            other += 1
        seq += 1
    elapsed = time.monotonic() - start
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        info = request("GET", f"{base}/sessions/{session}", token)[1]
        if info["frames_integrated"] + info["frames_rejected"] >= acked:
            break
        time.sleep(0.2)
    time.sleep(1.0)
    done.set()
    listener.join(5)
    result.update(
        offered=seq, acked=acked, refused=refused, other=other, elapsed=elapsed, latencies=latencies,
        integrated=info["frames_integrated"], rejected=info["frames_rejected"],
    )  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--stations", type=int, nargs="+", default=[1, 2, 4])
    args = parser.parse_args()
    frames = encoded_frames()
    tokens = {f"station{i}": f"bench-token-{i:04d}" for i in range(max(args.stations))}
    stations = ",".join(f"{k}={v}" for k, v in tokens.items())
    with scanfuse_server({"SCANFUSE_TOKENS": stations}, name="bench_service") as base:
        lines = [
            f"Machine: {machine()}; {datetime.date.today().isoformat()}; {args.seconds:.0f} s per run, 30 fps offered "
            "per station, 640x480 16-bit PNG (~90 KB) with poses, server and stations on the same 2 cores.",
            "",
            "| stations | offered / s (all) | acknowledged / s (all) | refused 429 | push -> live message p50 | p99 "
            "| acknowledged but lost |",
            "|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for count in args.stations:
            results = [dict() for _ in range(count)]
            threads = [
                threading.Thread(
                    target=station_run, args=(base, list(tokens.values())[i], frames, args.seconds, results[i])
                )
                for i in range(count)
            ]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            offered = sum(r["offered"] for r in results)
            acked = sum(r["acked"] for r in results)
            refused = sum(r["refused"] for r in results)
            lost = sum(max(0, r["acked"] - r["integrated"] - r["rejected"]) for r in results)
            latencies = np.concatenate([np.asarray(r["latencies"]) for r in results]) if acked else np.zeros(1)
            elapsed = max(r["elapsed"] for r in results)
            lines.append(
                f"| {count} | {offered / elapsed:.1f} | {acked / elapsed:.1f} | {refused / max(offered, 1):.0%} | "
                f"{np.percentile(latencies, 50) * 1e3:.0f} ms | {np.percentile(latencies, 99) * 1e3:.0f} ms | {lost} |"
            )
        print("\n".join(lines))


if __name__ == "__main__":
    main()
