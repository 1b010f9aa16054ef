"""The reliability suite's sizes (reduced or full) and its report table."""

from __future__ import annotations

import datetime
import os
import platform
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

FULL = os.environ.get("SCANFUSE_RELIABILITY", "reduced").strip().lower() == "full"


def sized(full: int, reduced: int) -> int:
    """``full`` in the full run, ``reduced`` otherwise (trial counts, durations, stations)."""
    return full if FULL else reduced


KILL_9_CANNOT_SHOW = (
    "What the kill -9 rows cannot show: that anything reached the disk. SIGKILL ends the process, not the kernel, so "
    "the page cache survives it and a restart reads back even writes that were never fsync'ed; only a power loss or "
    "a kernel crash would lose those. The durability protocol itself is therefore tested on its own, from the "
    "server's real system calls (`strace` attached to a running `scanfuse serve`): "
    "`tests/service/test_durability.py::test_nothing_is_acknowledged_before_it_is_durable` checks that session.json "
    "is written, fsync'ed, renamed into place and its folder fsync'ed (and a new session folder's entry fsync'ed in "
    "sessions/) before the 201, and that a pushed frame's bytes in depth.mcap and frames.jsonl are written and "
    "fsync'ed before the 202; it fails if any of those fsyncs is removed."
)


@dataclass
class Report:
    """Rows of the reliability table: what was tried, how much of it, what happened, what was lost."""

    rows: list[tuple[str, str, str, str, str]] = field(default_factory=list)

    def add(self, area: str, check: str, *, amount: str, result: str, lost: str = "nothing") -> None:
        """One row; ``area`` is load, faults or hostile input; ``lost`` what was lost (must be nothing acknowledged)."""
        self.rows.append((area, check, amount, result, lost))

    def markdown(self) -> str:
        cpu = "unknown CPU"
        try:
            for line in Path("/proc/cpuinfo").read_text().splitlines():
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
        except OSError:
            pass
        lines = [
            "# Reliability",
            "",
            f"{'Full' if FULL else 'Reduced'} run of `tests/reliability/` on {datetime.date.today()}, {cpu}, "
            f"{os.cpu_count()} cores, Python {platform.python_version()}. `make reliability` runs the full suite and "
            "rewrites this file; `make test` runs the reduced one (out/reliability/RELIABILITY.md).",
            "",
            KILL_9_CANNOT_SHOW,
            "",
            "| area | check | amount | result | lost |",
            "| --- | --- | --- | --- | --- |",
        ]
        order = {"load": 0, "faults": 1, "hostile input": 2}
        for row in sorted(self.rows, key=lambda r: order.get(r[0], 3)):
            lines.append("| " + " | ".join(cell.replace("|", "\\|") for cell in row) + " |")
        return "\n".join(lines) + "\n"
