"""Live page benchmark: is the operator's page responsive while a session gets 30 (and 60) updates a second?

    .venv/bin/python benchmarks/bench_page.py [--seconds 15] [--rates 0 30 60] [--repeats 3]

A real `scanfuse serve` on loopback; a station pushes frames of the shipped recording (every 8th pixel: 80x60,
so that fusion keeps up with the rate) at a fixed rate to a push session (rate 0, the baseline: the same cloud,
no updates during the window); the page is open on that session in
Debian's headless chromium (WebGL on SwiftShader: no GPU). Measured in the page over the window: animation
frames per second and the p95 / max frame interval (what "responsive" means to the operator), long tasks (main
thread blocked > 50 ms), socket messages, DOM updates and cloud fetches per second. Medians of the repeats.
Server, station and browser share the machine's cores, as at a scanning station.
"""

from __future__ import annotations

import argparse
import datetime
import io
import json
import os
import shutil
import statistics
import sys
import threading
import time
import urllib.request
from typing import Any

import numpy as np
from _machine import machine  # run as a script: benchmarks/ is on sys.path
from _server import scanfuse_server
from PIL import Image
from playwright.sync_api import sync_playwright

from ingest import DepthFrame, open_source
from ingest.sample_data import DEFAULT_RECORDING, sample_path

STRIDE = 8
CHROMIUM_ARGS = ["--enable-unsafe-swiftshader", "--use-angle=swiftshader", "--disable-dev-shm-usage"]
FRAME_PROBE = """
window.__frames = [];
window.__longTasks = 0;
(function tick(t) { window.__frames.push(t); requestAnimationFrame(tick); })(performance.now());
new PerformanceObserver((list) => { window.__longTasks += list.getEntries().length; })
  .observe({ type: 'longtask', buffered: false });
"""


def small_frames() -> list[tuple[bytes, str]]:
    """(PNG, query) of the recording's frames at every STRIDE-th pixel, intrinsics scaled to match."""
    out = []
    for frame in open_source("recording", path=sample_path(DEFAULT_RECORDING)):
        if not isinstance(frame, DepthFrame) or frame.pose is None:
            raise SystemExit("bench_page: the shipped recording's frames are depth frames with poses")
        depth = frame.depth[::STRIDE, ::STRIDE]
        raw = np.where(np.isfinite(depth), np.round(depth * 1000), 65535).astype(np.uint16)
        buffer = io.BytesIO()
        Image.fromarray(raw).save(buffer, format="PNG")
        K = frame.K / STRIDE
        pose = ",".join(f"{v:.9g}" for v in frame.pose.ravel())
        query = f"fx={K[0, 0]}&fy={K[1, 1]}&cx={K[0, 2]}&cy={K[1, 2]}&depth_scale=1000&pose={pose}"
        out.append((buffer.getvalue(), query))
    return out


def post(url: str, body: bytes | None = None, content_type: str = "application/json") -> tuple[int, Any]:
    req = urllib.request.Request(url, data=body, method="POST", headers={"Content-Type": content_type})
    try:
        with urllib.request.urlopen(req, timeout=30) as response:
            return response.status, json.loads(response.read() or b"null")
    except urllib.error.HTTPError as error:
        return error.code, None


def push_at(base: str, session: str, frames: list[tuple[bytes, str]], rate: float, stop: threading.Event) -> int:
    sent, start = 0, time.monotonic()
    while not stop.is_set():
        png, query = frames[sent % len(frames)]
        status, _ = post(f"{base}/sessions/{session}/frames?{query}&seq={sent}", png, "image/png")
        sent += status == 202
        delay = start + (sent + 1) / rate - time.monotonic()
        if delay > 0:
            stop.wait(delay)
    return sent


def push_all(base: str, session: str, frames: list[tuple[bytes, str]]) -> int:
    for seq, (png, query) in enumerate(frames):
        post(f"{base}/sessions/{session}/frames?{query}&seq={seq}", png, "image/png")
    return 0


def run_once(base: str, browser: Any, frames: list[tuple[bytes, str]], rate: float, seconds: float) -> dict[str, Any]:
    _, created = post(f"{base}/sessions", json.dumps({"source": {"kind": "push"}}).encode())
    session = created["id"]
    page = browser.new_page(viewport={"width": 1400, "height": 860})
    page.add_init_script(FRAME_PROBE)
    page.goto(f"{base}/view/{session}")
    page.wait_for_function("() => window.scanfuse && window.scanfuse.state.sessionId !== null")
    stop = threading.Event()
    pushed: list[int] = []
    if rate > 0:
        pusher = threading.Thread(target=lambda: pushed.append(push_at(base, session, frames, rate, stop)))
    else:  # the baseline: 45 frames fused, then the page idles with the cloud shown
        pusher = threading.Thread(target=lambda: pushed.append(push_all(base, session, frames)))
    pusher.start()
    time.sleep(3.0)  # warm-up: the first cloud, the first regions
    read = (
        "() => ({...window.scanfuse.debug, frames: window.__frames.length, t: performance.now(), "
        "long: window.__longTasks})"
    )
    before = page.evaluate(read)
    first_frame = before["frames"]
    time.sleep(seconds)
    after = page.evaluate(read)
    stamps = page.evaluate(f"() => window.__frames.slice({first_frame})")
    stop.set()
    pusher.join()
    page.close()
    span = (after["t"] - before["t"]) / 1000
    intervals = np.diff(stamps)
    return {
        "rate": rate,
        "pushed_per_s": pushed[0] / (seconds + 3.0),
        "fps": (after["frames"] - before["frames"]) / span,
        "p95_frame_ms": float(np.percentile(intervals, 95)),
        "max_frame_ms": float(intervals.max()),
        "long_tasks": after["long"] - before["long"],
        "messages_per_s": (after["messages"] - before["messages"]) / span,
        "frame_messages_per_s": (after["frameMessages"] - before["frameMessages"]) / span,
        "dom_updates_per_s": (after["domUpdates"] - before["domUpdates"]) / span,
        "cloud_fetches_per_s": (after["cloudFetches"] - before["cloudFetches"]) / span,
        "renders_per_s": (after["renders"] - before["renders"]) / span,
        "points_drawn": after["cloudPointsDrawn"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=15.0)
    parser.add_argument("--rates", type=float, nargs="+", default=[0.0, 30.0, 60.0], help="0: no updates (baseline)")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    chromium = os.environ.get("SCANFUSE_CHROMIUM") or shutil.which("chromium")
    if chromium is None:
        sys.exit("bench_page: no chromium (Debian: apt-get install chromium, or set SCANFUSE_CHROMIUM)")
    frames = small_frames()
    with scanfuse_server({"SCANFUSE_SERVER__QUEUE_SIZE": "64"}, name="bench_page") as base:
        print(f"# bench_page {datetime.date.today()} on {machine()}")
        print(f"# {args.seconds:g} s windows, {args.repeats} repeats, medians; frames 80x60 PNG with poses")
        with sync_playwright() as playwright:
            browser = playwright.chromium.launch(executable_path=chromium, args=CHROMIUM_ARGS)
            for rate in args.rates:
                runs = [run_once(base, browser, frames, rate, args.seconds) for _ in range(args.repeats)]
                median = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
                print(
                    f"updates {rate:4.0f}/s: pushed {median['pushed_per_s']:5.1f}/s | page {median['fps']:5.1f} fps, "
                    f"p95 frame {median['p95_frame_ms']:5.1f} ms, max {median['max_frame_ms']:6.1f} ms, "
                    f"long tasks {median['long_tasks']:.0f} | socket {median['messages_per_s']:5.1f} msg/s "
                    f"({median['frame_messages_per_s']:5.1f} frame msg/s), DOM {median['dom_updates_per_s']:5.1f}/s, "
                    f"WebGL renders {median['renders_per_s']:4.1f}/s, "
                    f"cloud fetches {median['cloud_fetches_per_s']:4.2f}/s of {median['points_drawn']:.0f} points"
                )
            browser.close()


if __name__ == "__main__":
    main()
