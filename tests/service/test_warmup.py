"""`python -m service.warmup` (run by make's set-up and the Docker image) compiles the kernels a session uses."""

from __future__ import annotations

import json
import subprocess
import sys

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
