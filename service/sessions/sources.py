"""A source session's frames: ``open_source`` with the session's options, a looping recording pass after pass."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

from ingest import Frame, open_source


def source_options(source: dict[str, Any]) -> dict[str, Any]:
    """open_source's options for a session source (kind, the session's own keys and ``loop`` removed: a
    session loops a recording itself, pass by pass, so that the passes are counted and bounded)."""
    return {k: v for k, v in source.items() if k not in ("kind", "max_frames", "loop")}


def loops(source: dict[str, Any]) -> bool:
    """Whether the session replays its source again and again (only recordings loop)."""
    return source.get("kind") == "recording" and bool(source.get("loop"))


class SourcePasses:
    """The frames of ``source``: one pass, or for a looping recording at most ``passes`` passes. The first pass
    is opened at once (a bad path or option raises here, to the caller); ``on_pass(n)`` is called after the
    n-th pass has been read."""

    def __init__(self, source: dict[str, Any], *, passes: int) -> None:
        if passes < 1:
            raise ValueError(f"passes must be at least 1, got {passes}")
        self.kind, self.options = str(source["kind"]), source_options(source)
        self.passes = passes if loops(source) else 1
        self.on_pass: Callable[[int], None] | None = None
        self._first: Any = open_source(self.kind, **self.options)

    def __iter__(self) -> Iterator[Frame]:
        frames, done = self._first, 0
        while True:
            yield from frames
            done += 1
            if self.on_pass is not None:
                self.on_pass(done)
            if done >= self.passes:
                return
            frames = open_source(self.kind, **self.options)
