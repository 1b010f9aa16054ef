"""When a refresh of the fused cloud's statistics should sum every cell afresh instead of updating the queued ones.

    .venv/bin/python benchmarks/bench_refresh_policy.py [--every 5] [--repeats 3] [--shares 0.25 0.75]

The shipped recording at 1 cm, once and then its first 15 frames again (as a looping replay sees them), its
statistics refreshed after every ``--every`` frames, as a live session does while frames keep coming. A refresh
updates the cells queued since the last one (their terms now minus then) unless more than ``share`` of the
cells are queued (``fusion.fused_cloud._PENDING_SHARE``, between 2^16 and 2^18 cells): then it sums every cell
afresh. Each share is run ``--repeats`` times, the shares alternating; reported per share: the total refresh
time (median), how many refreshes summed everything afresh, and the median of the refreshes of the second half
(the larger cloud).
"""

from __future__ import annotations

import argparse
import datetime
import statistics
import time

from _machine import machine  # run as a script: benchmarks/ is on sys.path

import fusion.fused_cloud as fused_cloud
from ingest import Frame, open_source
from ingest.sample_data import DEFAULT_RECORDING, sample_path
from service.pipeline import ScanSession


def one_run(frames: list[Frame], *, share: float, every: int) -> tuple[float, int, list[float]]:
    fused_cloud._PENDING_SHARE = share
    session = ScanSession()
    cloud = session.cloud
    total, full, each = 0.0, 0, []
    for number, frame in enumerate(frames, start=1):
        session.add_frame(frame)
        if number % every == 0:
            full += cloud._rebuild
            start = time.perf_counter()
            cloud.refresh()
            seconds = time.perf_counter() - start
            total += seconds
            each.append(seconds)
    return total, full, each


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--every", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--shares", type=float, nargs="+", default=[0.25, 0.75])
    args = parser.parse_args()
    recording = list(open_source("recording", path=sample_path(DEFAULT_RECORDING)))
    frames = recording + recording[:15]
    one_run(frames[: args.every], share=args.shares[0], every=args.every)  # compiled and cached before timing
    runs: dict[float, list[tuple[float, int, list[float]]]] = {share: [] for share in args.shares}
    for _ in range(args.repeats):
        for share in args.shares:
            runs[share].append(one_run(frames, share=share, every=args.every))
    print(f"Machine: {machine()}; {datetime.date.today().isoformat()}; {len(frames)} frames, a refresh every "
          f"{args.every}; medians of {args.repeats} runs, the shares alternating.\n")  # fmt: skip
    print("| share of cells queued before a refresh sums all afresh | total refresh time (s) | refreshes summing "
          "all afresh | median refresh, second half (s) | ratio of total to the first share's |")  # fmt: skip
    print("| --- | --- | --- | --- | --- |")
    first = statistics.median(total for total, _, _ in runs[args.shares[0]])
    for share in args.shares:
        total = statistics.median(t for t, _, _ in runs[share])
        full = statistics.median(f for _, f, _ in runs[share])
        late = statistics.median(s for _, _, each in runs[share] for s in each[len(each) // 2 :])
        print(f"| {share:g} | {total:.1f} | {full:g} of {len(runs[share][0][2])} | {late:.2f} | {total / first:.2f} |")


if __name__ == "__main__":
    main()
