"""``scanfuse simulate MESH``: a simulated scanning station closing the loop through a real server.

A virtual stereo camera renders the mesh (``ingest.sources.simulated``) from the current pose, pushes the frame
with its pose to a session of the server (``POST /sessions/{id}/frames``), waits until it is fused, measures the
surface coverage from the fused cloud (``GET /sessions/{id}/cloud?format=bin``), then moves where the strategy
says: ``next-views`` (``GET /sessions/{id}/next_views?k=1``), ``regions`` (the first of ``GET
/sessions/{id}/regions``) or ``random``. Without ``--server`` it starts a server of its own on a loopback port,
with the planner set for this station (workspace, radius, ranges); a server of yours should have the same
``SCANFUSE_PLANNER__*`` settings. Prints the coverage after each view and the curve at the end.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
import urllib.parse
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from service.cli.common import Commands, fail

if TYPE_CHECKING:
    from service.cli.stream import Station as HttpStation
    from service.simulation import Station

NAME = "scanfuse simulate"
PROTOBUF = "application/x-protobuf"
FUSED_TIMEOUT_S = 60.0


def add_parser(commands: Commands) -> None:
    parser = commands.add_parser(
        "simulate", help="a simulated station scanning a mesh through a server; prints coverage"
    )
    parser.add_argument("mesh", help="a triangle mesh (PLY, OBJ, STL, OFF) in metres, +z up")
    parser.add_argument("--strategy", choices=("next-views", "regions", "random"), default="next-views")
    parser.add_argument("--views", type=int, default=20, help="views to take (default 20)")
    parser.add_argument("--goal", type=float, default=None, help="stop once the coverage reaches this share")
    scene = parser.add_mutually_exclusive_group()
    scene.add_argument("--box", action="store_true", help="put the object in an open box that occludes it")
    scene.add_argument("--table", action="store_true", help="stand the object on a table among boxes and cylinders")
    parser.add_argument(
        "--workspace", choices=("sphere", "hemisphere"), default=None,
        help="where the camera goes (default: sphere; hemisphere with --box or --table)",
    )  # fmt: skip
    parser.add_argument(
        "--radius", type=float, default=None, help="workspace radius, metres (default: 2.3x the object)"
    )
    parser.add_argument("--voxel", type=float, default=0.002, help="cell size of the session, metres (default 0.002)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the noise and the random views")
    parser.add_argument("--server", default=None, help="a server's base URL (default: start one on a loopback port)")
    parser.add_argument("--token", default=None, help="the station's token (default: $SCANFUSE_TOKEN)")
    parser.add_argument("--out", type=Path, default=None, help="write the coverage curve as JSON here")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ingest.sources.simulated import SimulatedCamera, mesh_scene
    from service.cli.stream import Station as HttpStation
    from service.cli.stream import StreamError
    from service.simulation import Station, default_radius, run_loop

    if args.views < 1:
        return fail(NAME, f"--views must be >= 1, got {args.views}", 2)
    if args.goal is not None and not 0 < args.goal <= 1:
        return fail(NAME, f"--goal must be in (0, 1], got {args.goal}", 2)
    try:
        scene = mesh_scene(args.mesh, box=args.box, table=args.table)
        radius = args.radius if args.radius is not None else default_radius(scene)
        station = Station(SimulatedCamera(scene, seed=args.seed), workspace=args.workspace or
                          ("hemisphere" if args.box or args.table else "sphere"), radius_m=radius,
                          seed=args.seed)  # fmt: skip
    except ValueError as exc:
        return fail(NAME, str(exc), 2)
    token = args.token if args.token is not None else os.environ.get("SCANFUSE_TOKEN")
    try:
        with _server(args.server, station) as url:
            http = HttpStation(server=url, token=token, reconnect_timeout_s=30.0)
            session = _create_session(http, args.voxel)
            sys.stdout.write(f"{NAME}: {scene.name}, strategy {args.strategy}, session {session} on {url}\n")

            def on_step(step: Any) -> None:
                sys.stdout.write(f"view {step.view}: coverage {step.coverage:.4f} ({step.cells} cells, next view "
                                 f"in {step.plan_s * 1000:.0f} ms)\n")  # fmt: skip
                sys.stdout.flush()

            steps = run_loop(
                station,
                strategy=args.strategy,
                views=args.views,
                push=lambda frame: _push(http, session, frame),
                next_pose=lambda strategy: _next_pose(http, session, strategy),
                goal=args.goal,
                on_step=on_step,
            )
    except (StreamError, ValueError, RuntimeError) as exc:
        return fail(NAME, str(exc))
    curve = [round(s.coverage, 4) for s in steps]
    sys.stdout.write(f"coverage curve ({args.strategy}): {' '.join(f'{c:.3f}' for c in curve)}\n")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        record = {"mesh": str(args.mesh), "strategy": args.strategy, "box": args.box, "table": args.table,
                  "seed": args.seed, "radius_m": radius, "voxel_size_m": args.voxel, "coverage": curve}  # fmt: skip
        args.out.write_text(json.dumps(record, indent=1) + "\n")
    return 0


@contextmanager
def _server(url: str | None, station: Station) -> Iterator[str]:
    """``url``, or a server of this process on a free loopback port with the station's planner settings."""
    if url is not None:
        yield url
        return
    import socket

    import uvicorn

    from service.api import create_app
    from service.settings import PlannerSettings, Settings

    settings = Settings()
    planner = PlannerSettings.model_validate({**settings.planner.model_dump(), **station.planner_options()})
    settings = settings.model_copy(update={
        "planner": planner, "data_dir": None, "tokens": "",
        "server": settings.server.model_copy(update={"default_session": False, "host": "127.0.0.1"}),
    })  # fmt: skip
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    config = uvicorn.Config(
        create_app(settings), log_level="warning", ws_per_message_deflate=settings.server.ws_compression
    )
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, name="server", daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            raise RuntimeError("the simulation's own server did not start")
        time.sleep(0.05)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout=10)
        sock.close()


def _create_session(http: HttpStation, voxel: float) -> str:
    from service.cli.stream import StreamError, _detail

    body = json.dumps({"source": {"kind": "push"}, "voxel_size_m": voxel}).encode()
    status, data = http.call("POST", "/sessions", body, "application/json")
    if status != 201:
        raise StreamError(f"cannot create a session: {status} {_detail(data)}")
    return str(data["id"])


def _push(http: HttpStation, session: str, frame: Any) -> tuple[np.ndarray, float]:
    """Push one frame, wait until it is fused; (fused cell positions (N, 3), voxel size)."""
    from ingest.frame_codecs import encode_img_frame
    from service.cli.stream import StreamError, _detail, _query

    path = f"/sessions/{urllib.parse.quote(session)}"
    status, data = http.call(
        "POST", f"{path}/frames?{_query(frame, no_poses=False)}", encode_img_frame(frame), PROTOBUF
    )
    if status != 202:
        raise StreamError(f"view {frame.seq} refused: {status} {_detail(data)}")
    deadline = time.monotonic() + FUSED_TIMEOUT_S
    while True:
        status, data = http.call("GET", path)
        if status != 200:
            raise StreamError(f"session {session}: {status} {_detail(data)}")
        if data["frames_integrated"] + data["frames_rejected"] > frame.seq:
            break
        if time.monotonic() > deadline:
            raise StreamError(f"view {frame.seq} was not fused within {FUSED_TIMEOUT_S:g} s")
        time.sleep(0.02)
    status, _, raw = http.request("GET", f"{path}/cloud?format=bin&max_points=5000000", raw=True)
    if status != 200:
        raise StreamError(f"session {session}: the cloud answered {status}")
    rows = np.frombuffer(raw, dtype="<f4").reshape(-1, 4)
    return rows[:, :3].astype(np.float64), float(data["voxel_size_m"])


def _next_pose(http: HttpStation, session: str, strategy: str) -> np.ndarray | None:
    from service.cli.stream import StreamError, _detail
    from service.simulation import region_pose

    path = f"/sessions/{urllib.parse.quote(session)}"
    if strategy == "regions":
        status, data = http.call("GET", f"{path}/regions?limit=5")
        if status != 200:
            raise StreamError(f"regions: {status} {_detail(data)}")
        return region_pose([(r["next_view"]["position"], r["next_view"]["target"]) for r in data])
    status, data = http.call("GET", f"{path}/next_views?k=1")
    if status != 200:
        raise StreamError(f"next_views: {status} {_detail(data)}")
    views = data["views"]
    return np.asarray(views[0]["pose"], dtype=np.float64).reshape(4, 4) if views else None
