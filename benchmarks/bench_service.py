"""Push benchmark: stations push 640x480 frames at 30 fps over loopback to a real `scanfuse serve`.

    .venv/bin/python benchmarks/bench_service.py [--seconds 60] [--stations 1 4] [--transports post ws ws-credit]
        [--encodings png protobuf] [--repeats 3] [--server-env NAME=VALUE ...] [--compare-env NAME=VALUE ...]

With ``--compare-env``, a second server with those settings (beside ``--server-env``'s) runs beside the first and
every case alternates between the two in the same run: a table for each, then the ratios of the first to the
second.

Each station has its own push session and a WebSocket client on /sessions/{id}/live, and pushes either one POST
per frame (waiting for each answer) or over one ``WS /sessions/{id}/ingest`` (up to 8 frames unacknowledged;
``ws-credit``: up to 8 unacknowledged or queued by the last acknowledgement's ``queue_depth``, as ``scanfuse stream
--window 8`` keeps them, ``ws-credit:N`` the same with a window of N (``ws-credit:2``: the client's default); with
both ws transports, or ``ws-credit`` and a ``ws-credit:N``, their ratios are printed too).
Reported per run: frames acknowledged per second, refused (429: fusion behind), fused per second, the pixel
strides the server fused at (load shedding), push -> live-message latency (p50, p99, client clock, accepted
frames), how many frames the live statistics (the figures each frame message carries) lag that frame, their
age (the time since the frame they are as of was told, both ends on the client's clock), how many frames
the cells' own statistics lag (``refresh_stale_frames`` of the frame messages; of the stats messages where the
frame messages do not carry it, as before 2026-12-25), the server's CPU, and
acknowledged frames lost (acknowledged but never integrated; must be 0).
Frames: the shipped 7-Scenes recording as 16-bit PNG with its poses, cycled.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import io
import json
import struct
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

from ingest import DepthFrame, open_source
from ingest.frame_codecs import encode_img_frame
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
    except (urllib.error.URLError, OSError):  # e.g. a 429 sent before the body was read: the upload is cut off
        return 0, None


Frames = list[tuple[bytes, str, str]]  # (body, POST query, content type)
PROTOBUF = "application/x-protobuf"


def encoded_frames(encoding: str) -> Frames:
    """The shipped recording's frames as 16-bit PNG (``png``, intrinsics in the query) or DepthAI ImgFrame
    protobuf (``protobuf``, RAW16: larger, no decompression)."""
    out = []
    for frame in open_source("recording", path=sample_path(DEFAULT_RECORDING)):
        if not isinstance(frame, DepthFrame) or frame.pose is None:
            raise SystemExit("bench_service: the shipped recording's frames are depth frames with poses")
        pose = ",".join(f"{v:.9g}" for v in frame.pose.ravel())
        if encoding == "protobuf":
            out.append((encode_img_frame(frame), f"pose={pose}", PROTOBUF))
            continue
        raw = np.where(np.isfinite(frame.depth), np.round(frame.depth * 1000), 65535).astype(np.uint16)
        buffer = io.BytesIO()
        Image.fromarray(raw).save(buffer, format="PNG")
        K = frame.K
        query = f"fx={K[0, 0]}&fy={K[1, 1]}&cx={K[0, 2]}&cy={K[1, 2]}&pose={pose}"
        out.append((buffer.getvalue(), query, "image/png"))
    return out


def header_of(query: str, content_type: str, seq: int) -> bytes:
    """The stream header (``service.api.routes.ingest``) of a frame whose POST query is ``query``."""
    fields: dict[str, Any] = dict(item.split("=", 1) for item in query.split("&"))
    header: dict[str, Any] = {k: float(fields[k]) for k in ("fx", "fy", "cx", "cy") if k in fields}
    header.update(content_type=content_type, pose=[float(v) for v in fields["pose"].split(",")], seq=seq,
                  timestamp=seq / 30)  # fmt: skip
    encoded = json.dumps(header).encode()
    return struct.pack(">I", len(encoded)) + encoded


def station_run(base: str, token: str, frames: Frames, seconds: float, result: dict[str, Any], transport: str) -> None:
    status, created = request(
        "POST", f"{base}/sessions", token, json.dumps({"source": {"kind": "push"}}).encode(), "application/json"
    )
    session = created["id"]
    sent: dict[int, float] = {}
    latencies: list[float] = []
    behind: list[int] = []  # stale_frames of each frame message: frames its statistics lag that frame
    ages: list[float] = []  # seconds since the frame its statistics are as of was told (client clock)
    told_at: dict[int, float] = {}  # frames_integrated -> when the first frame message with that count came
    # refresh_stale_frames of each frame message (of each stats message from a server whose frame messages do not
    # carry it, before 2026-12-25): frames the cells' own statistics lag
    cells_behind: list[int] = []
    from_stats: list[int] = []
    done = threading.Event()

    def listen() -> None:
        with connect(f"{base.replace('http', 'ws')}/sessions/{session}/live?token={token}") as ws:
            while not done.is_set():
                try:
                    message = json.loads(ws.recv(timeout=0.5))
                except TimeoutError:
                    continue
                now = time.monotonic()
                if message.get("type") == "frame":
                    told_at.setdefault(int(message["frames_integrated"]), now)
                if message.get("type") == "frame" and message.get("accepted") and message["seq"] in sent:
                    latencies.append(now - sent[message["seq"]])
                    if message.get("refresh_stale_frames") is not None:
                        cells_behind.append(int(message["refresh_stale_frames"]))
                    if message["stale_frames"] is not None:
                        behind.append(int(message["stale_frames"]))
                        as_of = told_at.get(int(message["frames_integrated"]) - int(message["stale_frames"]))
                        if as_of is not None:
                            ages.append(now - as_of)
                elif message.get("type") == "stats" and not done.is_set():
                    from_stats.append(int(message["refresh_stale_frames"]))

    listener = threading.Thread(target=listen, daemon=True)
    listener.start()
    time.sleep(0.5)
    acked = refused = other = 0
    start = time.monotonic()
    seq = 0
    if transport.startswith("ws"):
        credit, window = transport.startswith("ws-credit"), credit_window(transport)
        acked, refused, other, seq = stream_frames(
            base, token, session, frames, seconds, sent, credit=credit, window=window
        )
    while transport == "post" and time.monotonic() - start < seconds:
        due = start + seq / 30.0
        if due > time.monotonic():
            time.sleep(max(0.0, due - time.monotonic()))
        body, query, content_type = frames[seq % len(frames)]
        sent[seq] = time.monotonic()
        status, _ = request(
            "POST",
            f"{base}/sessions/{session}/frames?{query}&seq={seq}&timestamp={seq / 30:.6f}",
            token,
            body,
            content_type,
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
    request("DELETE", f"{base}/sessions/{session}", token)  # its cloud's memory back before the next run
    result.update(
        offered=seq, acked=acked, refused=refused, other=other, elapsed=elapsed, latencies=latencies,
        integrated=info["frames_integrated"], rejected=info["frames_rejected"], strides=info["strides"], behind=behind,
        ages=ages, cells_behind=cells_behind or from_stats,
    )  # fmt: skip


def stream_frames(
    base: str,
    token: str,
    session: str,
    frames: Frames,
    seconds: float,
    sent: dict[int, float],
    *,
    credit: bool,
    window: int = 8,
) -> tuple[int, int, int, int]:
    """Offer 30 fps over one ingest WebSocket, at most ``window`` frames unacknowledged (a frame due while they
    wait is not sent, as a camera drops it: counted in "other"); with ``credit``, at most ``window``
    unacknowledged plus the session's queue depth of the last acknowledgement (frames acknowledged but not fused
    yet); (acked, refused, other, offered)."""
    url = f"{base.replace('http', 'ws')}/sessions/{session}/ingest"
    counts = {"ack": 0, "refused": 0, "other": 0, "sent": 0}
    queued = [0]  # the queue depth the last acknowledgement gave
    finished = threading.Event()
    with connect(url, additional_headers={"Authorization": f"Bearer {token}"}, max_size=None) as ws:

        def read() -> None:
            while not finished.is_set() or counts["ack"] + counts["refused"] + counts["other"] < counts["sent"]:
                try:
                    answer = json.loads(ws.recv(timeout=0.5))
                except TimeoutError:
                    continue
                kind = "ack" if answer["type"] == "ack" else "refused" if answer.get("status") == 429 else "other"
                if kind == "ack":
                    queued[0] = int(answer["queue_depth"])
                else:
                    sent.pop(answer.get("seq"), None)
                counts[kind] += 1

        reader = threading.Thread(target=read, daemon=True)
        reader.start()
        start, seq = time.monotonic(), 0
        while time.monotonic() - start < seconds:
            due = start + seq / 30.0
            if due > time.monotonic():
                time.sleep(max(0.0, due - time.monotonic()))
            offered = seq
            seq += 1
            waiting = counts["sent"] - counts["ack"] - counts["refused"] - counts["other"]
            # the queue depth is as of the last acknowledgement: with nothing in flight no newer one comes
            if waiting >= window or (credit and waiting and waiting + queued[0] >= window):
                continue
            body, query, content_type = frames[offered % len(frames)]
            sent[offered] = time.monotonic()
            counts["sent"] += 1
            ws.send(header_of(query, content_type, offered) + body)
        finished.set()
        reader.join(120)
    return counts["ack"], counts["refused"], counts["other"] + seq - counts["sent"], seq


def credit_window(transport: str) -> int:
    """The window of a ws transport: N for ``ws-credit:N``, else 8."""
    return int(transport.split(":", 1)[1]) if ":" in transport else 8


def transport_name(text: str) -> str:
    """``--transports``' argument type: post, ws, ws-credit or ws-credit:N (N >= 1)."""
    if text in ("post", "ws", "ws-credit"):
        return text
    name, _, window = text.partition(":")
    if name == "ws-credit" and window.isdigit() and int(window) >= 1:
        return text
    raise argparse.ArgumentTypeError(f"{text!r}: expected post, ws, ws-credit or ws-credit:N with N >= 1")


def cpu_busy() -> tuple[int, int]:
    """(busy, total) jiffies of this machine's CPUs so far (/proc/stat)."""
    values = [int(v) for v in open("/proc/stat").readline().split()[1:]]
    idle = values[3] + values[4]
    return sum(values) - idle, sum(values)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--stations", type=int, nargs="+", default=[1, 4])
    parser.add_argument(
        "--transports",
        nargs="+",
        type=transport_name,
        default=["post", "ws"],
        help="post, ws, ws-credit (the stream with at most 8 frames unacknowledged or queued: the acks' "
        "queue_depth) or ws-credit:N (a window of N)",
    )
    parser.add_argument("--encodings", nargs="+", choices=["png", "protobuf"], default=["png", "protobuf"])
    parser.add_argument("--repeats", type=int, default=3, help="runs of each case (medians reported)")
    parser.add_argument(
        "--server-env",
        nargs="+",
        default=[],
        metavar="NAME=VALUE",
        help="settings for the server beside its defaults, e.g. SCANFUSE_SERVER__SHED_LATENCY_S=0.15 (printed)",
    )
    parser.add_argument(
        "--compare-env",
        nargs="+",
        default=None,
        metavar="NAME=VALUE",
        help="a second server with these settings too, every case alternating between the two (ratios printed)",
    )
    args = parser.parse_args()
    server_env = dict(item.split("=", 1) for item in args.server_env if "=" in item)
    compare_env = dict(item.split("=", 1) for item in args.compare_env or [] if "=" in item)
    if len(server_env) != len(args.server_env) or len(compare_env) != len(args.compare_env or []):
        parser.error("--server-env and --compare-env take NAME=VALUE pairs")
    envs = [server_env] if args.compare_env is None else [server_env, {**server_env, **compare_env}]
    frames = {encoding: encoded_frames(encoding) for encoding in args.encodings}
    tokens = {f"station{i}": f"bench-token-{i:04d}" for i in range(max(args.stations))}
    stations = ",".join(f"{k}={v}" for k, v in tokens.items())
    cases = [(n, t, e) for n in args.stations for t in args.transports for e in args.encodings]
    runs: list[dict[tuple[int, str, str], list[dict[str, Any]]]] = [{case: [] for case in cases} for _ in envs]
    with contextlib.ExitStack() as servers:
        bases = [
            servers.enter_context(scanfuse_server({**env, "SCANFUSE_TOKENS": stations}, name="bench_service"))
            for env in envs
        ]
        for base in bases:  # kernels loaded, untimed
            one_run(base, list(tokens.values())[:1], frames[args.encodings[0]], 5.0, "post")
        for _ in range(args.repeats):  # the cases alternate, so that a noisy minute spreads over all of them
            for count, transport, encoding in cases:
                for server, base in enumerate(bases):
                    run = one_run(base, list(tokens.values())[:count], frames[encoding], args.seconds, transport)
                    runs[server][(count, transport, encoding)].append(run)
                    shown = {k: v for k, v in run.items() if k != "strides"}
                    print(f"server {server + 1}:", count, transport, encoding, shown, flush=True)
    lines: list[str] = []
    for env, results in zip(envs, runs, strict=True):
        lines += [*table(env, results, args.seconds, args.repeats, servers=len(envs)), ""]
    if len(envs) == 2:
        lines += ratios(runs[0], runs[1])
    for results in runs if {"ws", "ws-credit"} <= set(args.transports) else []:
        credit = {(n, "ws", e): r for (n, t, e), r in results.items() if t == "ws-credit"}
        plain = {case: r for case, r in results.items() if case[1] == "ws"}
        lines += ["", *ratios(credit, plain, title="ws-credit / ws")]
    for results in runs if "ws-credit" in args.transports else []:
        for narrower in sorted({t for _, t, _ in results if t.startswith("ws-credit:")}):
            chosen = {(n, "ws-credit", e): r for (n, t, e), r in results.items() if t == narrower}
            default = {case: r for case, r in results.items() if case[1] == "ws-credit"}
            lines += ["", *ratios(chosen, default, title=f"{narrower} / ws-credit")]
    print("\n".join(lines))


def table(
    env: dict[str, str],
    runs: dict[tuple[int, str, str], list[dict[str, Any]]],
    seconds: float,
    repeats: int,
    *,
    servers: int,
) -> list[str]:
    """The markdown table of one server's runs (medians), after a line naming the machine and the settings."""
    alternating = "the cases alternating" + (" between the two servers" if servers == 2 else "")
    lines = [
        f"Machine: {machine()}; {datetime.date.today().isoformat()}; {seconds:.0f} s per run, medians of "
        f"{repeats} runs ({alternating}); 30 fps offered per station, 640x480 frames of the shipped "
        "recording with poses (16-bit PNG ~90 KB, ImgFrame RAW16 ~600 KB), 1 cm cells; server and stations on the "
        "same 2 cores; server settings: " + (", ".join(f"{k}={v}" for k, v in env.items()) or "the defaults") + ".",
        "",
        "| stations | transport | frames | offered / s (all) | acknowledged / s | refused 429 | not sent (ws: 8 "
        "waiting), other | fused / s | frames per stride (all runs) | push -> live p50 | p99 | live statistics "
        "behind, frames p50 / max | live statistics' age, s p50 / max | cells' statistics behind, frames p50 / max "
        "| CPU busy | acknowledged but lost "
        "(all runs) |",
        "|---:|---|---|---:|---:|---:|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for (count, transport, encoding), results in runs.items():

        def median(key: str, results: list[dict[str, Any]] = results) -> float:
            return float(np.median([r[key] for r in results]))

        strides: dict[int, int] = {}
        for r in results:
            for stride, n in r["strides"].items():
                strides[int(stride)] = strides.get(int(stride), 0) + n
        total = max(sum(strides.values()), 1)
        shares = ", ".join(f"{k}: {n / total:.0%}" for k, n in sorted(strides.items()))
        lines.append(
            f"| {count} | {transport} | {encoding} | {median('offered'):.1f} | {median('acked'):.1f} | "
            f"{median('refused'):.0%} | "
            f"{median('not_sent'):.0%} | {median('fused'):.1f} | {shares} | {median('p50') * 1e3:.0f} ms | "
            f"{median('p99') * 1e3:.0f} ms | {median('behind_p50'):.0f} / {median('behind_max'):.0f} | "
            f"{median('age_p50'):.2f} / {median('age_max'):.2f} | "
            f"{median('cells_behind_p50'):.0f} / {median('cells_behind_max'):.0f} | "
            f"{median('cpu'):.0%} | {sum(r['lost'] for r in results)} |"
        )
    return lines


def ratios(
    first: dict[tuple[int, str, str], list[dict[str, Any]]],
    second: dict[tuple[int, str, str], list[dict[str, Any]]],
    *,
    title: str = "first server / second",
) -> list[str]:
    """The first runs' medians over the second's, per case (the first server's over the second's, or one
    server's stations with the credit window over those without)."""
    lines = [
        f"Ratios, {title} (medians): acknowledged / s, fused / s, push -> live p50, p99, live statistics' age max.",
        "",
        "| stations | transport | frames | acknowledged | fused | p50 | p99 | age max |",
        "|---:|---|---|---:|---:|---:|---:|---:|",
    ]
    for case in first:
        values = []
        for key in ("acked", "fused", "p50", "p99", "age_max"):
            a, b = (float(np.median([r[key] for r in runs[case]])) for runs in (first, second))
            values.append(f"{a / b:.2f}" if b else "-")
        lines.append(f"| {case[0]} | {case[1]} | {case[2]} | " + " | ".join(values) + " |")
    return lines


def one_run(base: str, tokens: list[str], frames: Frames, seconds: float, transport: str) -> dict[str, Any]:
    """One case: every station pushing for ``seconds``; the figures of the table's row (rates per second)."""
    results: list[dict[str, Any]] = [dict() for _ in tokens]
    threads = [
        threading.Thread(target=station_run, args=(base, token, frames, seconds, results[i], transport))
        for i, token in enumerate(tokens)
    ]
    busy0, total0 = cpu_busy()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    busy1, total1 = cpu_busy()
    offered = sum(r["offered"] for r in results)
    acked = sum(r["acked"] for r in results)
    latencies = np.concatenate([np.asarray(r["latencies"]) for r in results]) if acked else np.zeros(1)
    elapsed = max(r["elapsed"] for r in results)
    strides: dict[str, int] = {}
    for r in results:
        for stride, n in r["strides"].items():
            strides[stride] = strides.get(stride, 0) + n
    behind = [b for r in results for b in r["behind"]] or [0]
    ages = [a for r in results for a in r["ages"]] or [0.0]
    cells_behind = [b for r in results for b in r["cells_behind"]] or [0]
    return {
        "offered": offered / elapsed,
        "acked": acked / elapsed,
        "refused": sum(r["refused"] for r in results) / max(offered, 1),
        "not_sent": sum(r["other"] for r in results) / max(offered, 1),
        "fused": sum(r["integrated"] for r in results) / elapsed,
        "strides": strides,
        "p50": float(np.percentile(latencies, 50)),
        "p99": float(np.percentile(latencies, 99)),
        "behind_p50": float(np.median(behind)),
        "behind_max": float(max(behind)),
        "age_p50": float(np.median(ages)),
        "age_max": float(max(ages)),
        "cells_behind_p50": float(np.median(cells_behind)),
        "cells_behind_max": float(max(cells_behind)),
        "cpu": (busy1 - busy0) / max(total1 - total0, 1),
        "lost": sum(max(0, r["acked"] - r["integrated"] - r["rejected"]) for r in results),
    }


if __name__ == "__main__":
    main()
