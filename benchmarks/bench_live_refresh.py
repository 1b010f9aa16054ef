"""Live refreshes that defer the cells whose moments changed little (``FusedCloud.refresh(min_change=)``).

    .venv/bin/python benchmarks/bench_live_refresh.py [--stride 2] [--changes 0 0.1 0.25]

The shipped recording's 21 frames at 30 Hz swept back and forth four times (160 frames, as an operator sweeps
one object), fused at 1 cm, the statistics refreshed every 15 frames (0.5 s at 30 fps) with each ``min_change``,
beside a cloud refreshed exactly each time. Reported per min_change: the median refresh time, the cells left
deferred by the last refresh, and |lambda - exact lambda| (median and 99th percentile over all cells, the worst
refresh).
"""

from __future__ import annotations

import argparse
import datetime
import statistics
import time

import numpy as np
from _machine import machine  # run as a script: benchmarks/ is on sys.path

from fusion import FusedCloud
from ingest import frame_to_points, open_source
from ingest.sample_data import DEFAULT_RECORDING, sample_path
from service.pipeline import FIT_RADIUS_PX
from service.runtime import limit_blas_threads


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stride", type=int, default=2)
    parser.add_argument("--changes", type=float, nargs="+", default=[0.0, 0.1, 0.25])
    args = parser.parse_args()
    limit_blas_threads()
    frames = list(open_source("recording", path=sample_path(DEFAULT_RECORDING)))[:21]
    points = [frame_to_points(f, stride=args.stride, fit_radius_px=FIT_RADIUS_PX) for f in frames]
    sweep = (points + points[::-1][1:-1]) * 4
    warm = FusedCloud(0.01)
    warm.integrate(points[0].points, points[0].covariances, viewpoint=points[0].viewpoint)
    warm.refresh(min_change=0.1)  # compiled before timing
    rows = []
    for change in args.changes:
        deferring, exact = FusedCloud(0.01), FusedCloud(0.01)
        seconds, p50, p99 = [], [], []
        for number, p in enumerate(sweep, start=1):
            for cloud in (deferring, exact):
                cloud.integrate(p.points, p.covariances, viewpoint=p.viewpoint, confidence=p.confidence)
            if number % 15 == 0:
                start = time.perf_counter()
                deferring.refresh(min_change=change)
                seconds.append(time.perf_counter() - start)
                deferred = deferring.deferred_cells
                exact.refresh()
                n = deferring.cells
                error = np.abs(deferring._variation[:n] - exact._variation[:n])
                p50.append(float(np.median(error)))
                p99.append(float(np.percentile(error, 99)))
        rows.append(
            f"| {change:g} | {statistics.median(seconds):.2f} | {deferred} of {deferring.cells} | "
            f"{max(p50):.4f} | {max(p99):.4f} |"
        )
    print(f"Machine: {machine()}; {datetime.date.today().isoformat()}; {len(sweep)} frames at stride {args.stride}, "
          "1 cm, a refresh every 15 frames.\n")  # fmt: skip
    print("| min_change | median refresh (s) | cells deferred after the last | median abs(lambda error), worst | p99 |")
    print("| ---: | ---: | ---: | ---: | ---: |")
    print("\n".join(rows))


if __name__ == "__main__":
    main()
