"""Progress of the long commands on stderr, on tqdm: a bar redrawn in place on a terminal; elsewhere (a log, a
pipe) the same text as plain lines, one when the count has moved on by a tenth (frames: by 10) and the last one."""

from __future__ import annotations

import shutil
import sys
import time
from collections.abc import Callable
from types import TracebackType
from typing import TYPE_CHECKING, Any

from tqdm import tqdm

if TYPE_CHECKING:
    _Tqdm = tqdm[None]
else:
    _Tqdm = tqdm

_BAR = "[{bar:30}]"  # 30 cells, '#' done, '.' to go


class _Bar(_Tqdm):
    """tqdm with extra fields for its format (``fields()``) and, with ``plain``, a line per shown count."""

    monitor_interval = 0  # no monitor thread: it would redraw plain lines on its own clock

    def __init__(self, *, fields: Callable[[], dict[str, Any]], plain: bool, **options: Any) -> None:
        self._fields = fields
        self._plain = plain
        self._shown: float | None = None
        super().__init__(**options)

    @property
    def format_dict(self) -> dict[str, Any]:
        return {**super().format_dict, **self._fields()}

    def display(self, msg: str | None = None, pos: int | None = None) -> bool:
        if not self._plain:
            return bool(super().display(msg, pos))
        if msg is not None or self.n == self._shown:
            return False
        self._shown = self.n
        self.fp.write(str(self) + "\n")
        self.fp.flush()
        return True

    def close(self) -> None:
        if self._plain and not self.disable:
            self.display()  # the final count, once
            self.leave = False  # nothing on the line to keep or clear
        super().close()


class Progress:
    """One bar at a time on stderr, labelled ``label``; the command reports through one of three methods:
    ``step`` (frames, accepted or rejected, of ``total`` or an unknown number), ``stage`` (a job's named stages,
    each a bar of its own) or ``fraction`` (one computation in [0, 1]). Use it as a context manager, or close it."""

    def __init__(self, label: str, *, total: int | None = None) -> None:
        self.label = label
        self.total = total
        self.rejected = 0
        self.tracking: str | None = None
        self.start = time.perf_counter()
        self.tty = sys.stderr.isatty()
        self._bar: _Bar | None = None
        self._stage: str | None = None

    def step(self, *, accepted: bool, tracking: str | None = None) -> None:
        """One more frame; ``tracking``: the tracking state after it, for frames without poses."""
        if self._bar is None:
            counts = f"{{n}}/{self.total}" if self.total else "{n}"
            bar = f"{_BAR} " if self.total else ""
            line = f"{{desc}} {bar}{counts} frames, {{rejected}} rejected{{tracking}}, {{rate_noinv_fmt}}"
            self._open(line, total=self.total, every=10, unit=" frames")
        self.rejected += 0 if accepted else 1
        self.tracking = tracking
        self._advance(self._count + 1)

    def stage(self, name: str, done: int, total: int) -> None:
        """``done`` of ``total`` in stage ``name`` (a new name starts a new bar)."""
        if name != self._stage:
            self.close()  # the finished stage's last line still names it
            self._stage = name
            line = f"{{desc}} {{stage:>5}} {_BAR} {{n}}/{{total}} ({{seconds:.1f}} s)"
            self._open(line, total=total, every=max(1, total // 10))
        self._advance(done)

    def fraction(self, value: float) -> None:
        """Progress of one computation, ``value`` in [0, 1] (shown in whole percent)."""
        if self._bar is None:
            self._open("{desc}: {n:3.0f}% ({seconds:.1f} s)", total=100, every=10)
        self._advance(int(100 * min(max(value, 0.0), 1.0)))

    def count(self, done: int, total: int | None) -> None:
        """``done`` items of ``total`` (None: not known yet)."""
        if self._bar is None or (total is not None and self._bar.total != total):
            line = f"{{desc}} {_BAR} {{n}}/{{total}}" if total else "{desc} {n}"
            self._open(line, total=total, every=max(1, (total or 100) // 10))
        self._advance(done)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def __enter__(self) -> Progress:
        return self

    def __exit__(
        self, kind: type[BaseException] | None, error: BaseException | None, trace: TracebackType | None
    ) -> None:
        self.close()

    @property
    def _count(self) -> int:
        return 0 if self._bar is None else int(self._bar.n)

    def _advance(self, done: int) -> None:
        if self._bar is not None and done > self._bar.n:  # counts only move forward
            self._bar.update(done - self._bar.n)

    def _open(self, line: str, *, total: int | None, every: int, unit: str = "") -> None:
        self.close()
        self._bar = _Bar(
            fields=self._fields,
            plain=not self.tty,
            total=total,
            desc=self.label,
            unit=unit,
            bar_format=line,
            ascii=".#",
            file=sys.stderr,
            leave=True,
            # one bar, always on the first row; a terminal that reports no size counts as 80 columns
            ncols=shutil.get_terminal_size().columns if self.tty else None,
            nrows=20,
            # off a terminal: a line per `every`; on one, tqdm's own pace (10 redraws a second at most)
            miniters=None if self.tty else every,
            mininterval=0.1 if self.tty else 0.0,
        )

    def _fields(self) -> dict[str, Any]:
        return {
            "rejected": self.rejected,
            "tracking": f", {self.tracking}" if self.tracking else "",
            "stage": self._stage or "",
            "seconds": time.perf_counter() - self.start,
        }
