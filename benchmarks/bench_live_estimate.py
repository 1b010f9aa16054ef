"""The live confidence estimate (``FusedCloud.estimate_confidence``) beside the exact refresh it stands in for.

    .venv/bin/python benchmarks/bench_live_estimate.py [--frames 40] [--lagging 15] [--seeds 20]

The shipped recording's first ``--frames`` frames fused at 1 cm (stride 2), the statistics refreshed as a live
session does (min_change 0.25) ``--lagging`` frames before the end, so that they lag as they do while frames
come. Reported per sample size (blocks): the median time of an estimate, its median standard errors, its median
and largest |error| against the exact values (a second cloud of the same frames, refreshed exactly), and the share
of +-2 standard-error intervals that hold the exact value, over ``--seeds`` draws; beside them, what the cloud's
lagging statistics say and what bringing them up to date (an exact refresh) costs.
"""

from __future__ import annotations

import argparse
import datetime
import statistics
import time

from _machine import machine  # run as a script: benchmarks/ is on sys.path

from fusion import FusedCloud
from ingest import frame_to_points, open_source
from ingest.sample_data import DEFAULT_RECORDING, sample_path
from service.pipeline import FIT_RADIUS_PX, LIVE_MIN_CHANGE
from service.runtime import limit_blas_threads

THRESHOLD = 0.7  # the regions' default confidence threshold: what the live coverage counts


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--lagging", type=int, default=15)
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--blocks", type=int, nargs="+", default=[64, 128, 256, 1024])
    args = parser.parse_args()
    limit_blas_threads()
    frames = list(open_source("recording", path=sample_path(DEFAULT_RECORDING)))[: args.frames]
    points = [frame_to_points(f, stride=2, fit_radius_px=FIT_RADIUS_PX) for f in frames]
    lagging, exact = FusedCloud(0.01), FusedCloud(0.01)
    for number, p in enumerate(points, start=1):
        for cloud in (lagging, exact):
            cloud.integrate(p.points, p.covariances, viewpoint=p.viewpoint, confidence=p.confidence)
        if number == len(points) - args.lagging:
            lagging.refresh(min_change=LIVE_MIN_CHANGE)
    exact.refresh()
    true_mean, true_share, cells, _ = exact.confidence_summary(THRESHOLD)
    assert true_mean is not None and true_share is not None
    old_mean, old_share, _, stale = lagging.confidence_summary(THRESHOLD)
    lagging.estimate_confidence(THRESHOLD, blocks=2)  # compiled before timing
    rows = []
    for blocks in args.blocks:
        seconds, mean_se, share_se, mean_err, share_err, held = [], [], [], [], [], 0
        for seed in range(args.seeds):
            start = time.perf_counter()
            estimate = lagging.estimate_confidence(THRESHOLD, blocks=blocks, seed=seed)
            seconds.append(time.perf_counter() - start)
            assert estimate is not None
            mean_se.append(estimate.mean_confidence_se)
            share_se.append(estimate.coverage_se)
            mean_err.append(abs(estimate.mean_confidence - true_mean))
            share_err.append(abs(estimate.coverage - true_share))
            held += abs(estimate.mean_confidence - true_mean) <= 2 * estimate.mean_confidence_se
            held += abs(estimate.coverage - true_share) <= 2 * estimate.coverage_se
        rows.append(
            f"| {blocks} | {statistics.median(seconds) * 1e3:.1f} | {statistics.median(mean_se):.4f} / "
            f"{statistics.median(share_se):.4f} | {statistics.median(mean_err):.4f} / {max(mean_err):.4f} | "
            f"{statistics.median(share_err):.4f} / {max(share_err):.4f} | {held / (2 * args.seeds):.0%} |"
        )
    start = time.perf_counter()
    lagging.refresh()  # what the estimate stands in for: bringing the lagging statistics up to date
    refresh_s = time.perf_counter() - start
    print(
        f"Machine: {machine()}; {datetime.date.today().isoformat()}; the recording's first {len(points)} frames at "
        f"stride 2, 1 cm ({cells} cells), the statistics {stale} frames behind; {args.seeds} draws per size.\n"
    )
    print(
        f"Exact now: mean confidence {true_mean:.4f}, coverage (>= {THRESHOLD}) {true_share:.4f}. The lagging "
        f"statistics say {old_mean:.4f} / {old_share:.4f}; bringing them up to date took {refresh_s:.2f} s.\n"
    )
    print("| blocks | median ms | median se, mean / coverage | abs(error) mean, median / max | coverage, median / max "
          "| +-2 se holds the exact value |")  # fmt: skip
    print("| ---: | ---: | ---: | ---: | ---: | ---: |")
    print("\n".join(rows))


if __name__ == "__main__":
    main()
