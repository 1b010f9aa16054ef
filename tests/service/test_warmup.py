"""`python -m service.warmup` (run by make's set-up and the Docker image) compiles the kernels a session uses."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

KERNELS = {
    "fusion._cells": [
        "accumulate",
        "prepare_frame",
        "refresh_cells",
        "local_covariances",
        "sample_variation",
        "moment_change",
    ],
    "fusion.frame_fits": ["_grid_variation"],
    "fusion._tracking": ["vertex_map", "normal_map", "render_points", "normal_equations", "point_covariances_of_pose"],
}


def test_the_warm_up_compiles_every_kernel_of_a_sessions_live_path() -> None:
    """In a fresh interpreter nothing is compiled; after warm_up() each kernel has a compiled signature (loaded
    from numba's cache when the set-up has run, compiled otherwise)."""
    code = f"""
import importlib, json
kernels = {KERNELS!r}
def compiled():
    modules = {{m: importlib.import_module(m) for m in kernels}}
    return {{m + "." + k: len(getattr(modules[m], k).signatures) for m, ks in kernels.items() for k in ks}}
before = compiled()
from service.warmup import warm_up
seconds = warm_up()
print(json.dumps({{"before": before, "after": compiled(), "seconds": seconds}}))
"""
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True, timeout=600)
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert set(result["before"].values()) == {0}, result["before"]
    assert all(n >= 1 for n in result["after"].values()), result["after"]
    assert result["seconds"] > 0


# Run in a fresh interpreter: the warm-up, then a real uvicorn server of this app on a loopback port driven as a
# station drives it (frames of the shipped recording under each sensor's noise model, with and without poses; the
# maps, regions and next views; every job), then the numba kernels that gained a signature after the warm-up.
# Counted on the dispatchers, so the same whether the cache held the machine code or not.
SERVER_RUN = """
import json, sys, threading, time
import numba, uvicorn
from service.warmup import warm_up
warm_up()

def signatures():
    out = {}
    for name, module in list(sys.modules.items()):
        if name.split(".")[0] in ("fusion", "ingest", "service"):
            for attr, value in vars(module).items():
                if isinstance(value, numba.core.dispatcher.Dispatcher):
                    out[f"{value.py_func.__module__}.{value.py_func.__name__}"] = len(value.signatures)
    return out

from ingest import open_source
from ingest.sample_data import DEFAULT_RECORDING, sample_path
from service.api.app import create_app
from service.settings import Settings
from tests.utils.server import ALPHA, call, free_port, frame_query, png16

app = create_app(Settings(tokens=f"alpha={ALPHA}", data_dir=sys.argv[1]))  # the test's tmp_path
before = signatures()
port = free_port()
server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
thread = threading.Thread(target=server.run)
thread.start()
base = f"http://127.0.0.1:{port}"
deadline = time.monotonic() + 240

def waiting() -> bool:
    if time.monotonic() > deadline:
        raise SystemExit("the server did not answer in time")
    time.sleep(0.05)
    return True

while not server.started and waiting():
    pass
frames = list(open_source("recording", path=sample_path(DEFAULT_RECORDING)))[:2]
statuses = []
for sensor, posed in (("stereo", True), ("laser", True), ("structured_light", False), ("structured_light", True)):
    _, created = call("POST", f"{base}/sessions", token=ALPHA, body={"source": {"kind": "push"}})
    session = f"{base}/sessions/{created['id']}"
    for frame in frames:
        query = frame_query(frame, sensor=sensor)
        if not posed:  # tracked
            query = "&".join(part for part in query.split("&") if not part.startswith("pose="))
        statuses.append(call("POST", f"{session}/frames?{query}", token=ALPHA, body=png16(frame.depth),
                             content_type="image/png")[0])
    while (read := call("GET", session, token=ALPHA)[1])["frames_integrated"] + read["frames_rejected"] < 2:
        waiting()
statuses.append(call("GET", f"{session}/maps/confidence?origin=0,0,1&normal=0,0,1&extent=0.5&resolution=16",
                     token=ALPHA)[0])
statuses.append(call("POST", f"{session}/maps/likelihood/query", token=ALPHA, body={"points": [[0, 0, 1]]})[0])
statuses.append(call("GET", f"{session}/regions", token=ALPHA)[0])
statuses.append(call("GET", f"{session}/next_views?k=2", token=ALPHA)[0])
jobs = [("resample", {"max_variation": 0.01}), ("resample", {"target": read["cells"] + 1000}),
        ("compare", {"vertices": [[0, 0, 1], [0.1, 0, 1], [0, 0.1, 1]], "faces": [[0, 1, 2]]}),
        ("compare", {"vertices": [[0, 0, 1], [0.1, 0, 1]], "weights": [1.0, 1.0]}),
        ("reconstruct", {"resolution": 32, "iterations": 2})]
for kind, body in jobs:
    status, job = call("POST", f"{session}/{kind}", token=ALPHA, body=body)
    statuses.append(status)
    while (answer := call("GET", f"{base}{job['result_url']}", token=ALPHA))[0] == 409:
        waiting()
    statuses.append(answer[0])
server.should_exit = True
thread.join()
after = signatures()
print(json.dumps({"statuses": statuses, "kernels": len(after),
                  "compiled": sorted(k for k in after if after[k] > before.get(k, 0))}))
"""


def test_after_the_warm_up_a_servers_sessions_and_jobs_compile_no_kernel(tmp_path: Path) -> None:
    """What a server runs (sessions with and without poses under each noise model, maps, regions, next views and
    every job) finds each of its numba kernels compiled for the types it calls them with: none is compiled at a
    request, where it took half a minute or more on 2 cores (a first reconstruction job: 37 s)."""
    out = subprocess.run([sys.executable, "-c", SERVER_RUN, str(tmp_path)], check=True, capture_output=True, text=True,
                         timeout=600)  # fmt: skip
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["statuses"] == [202] * 8 + [200] * 4 + [202, 200] * 5, result["statuses"]
    assert result["kernels"] >= 40, result
    assert result["compiled"] == [], result["compiled"]
