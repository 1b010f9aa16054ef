"""The commands' progress on stderr (service.cli.progress, on tqdm): redrawn in place on a terminal, plain lines
elsewhere, with the counts, the stage names and the rejected frames."""

from __future__ import annotations

import io

import pytest

from service.cli.progress import Progress


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_off_a_terminal_frames_are_plain_lines_every_ten(monkeypatch: pytest.MonkeyPatch) -> None:
    stderr = io.StringIO()
    monkeypatch.setattr("sys.stderr", stderr)
    with Progress("scanfuse replay", total=25) as progress:
        for frame in range(25):
            progress.step(accepted=frame % 7 != 3)  # frames 3, 10, 17 and 24 rejected
    lines = stderr.getvalue().splitlines()
    assert "\r" not in stderr.getvalue()
    counts = [line.split("] ")[1].split(" frames")[0] for line in lines]
    assert counts == ["0/25", "10/25", "20/25", "25/25"]
    assert lines[-1].startswith("scanfuse replay [" + "#" * 30 + "] 25/25 frames, 4 rejected, ")
    assert lines[-1].endswith(" frames/s")


def test_stages_each_get_a_bar_named_after_them(monkeypatch: pytest.MonkeyPatch) -> None:
    stderr = io.StringIO()
    monkeypatch.setattr("sys.stderr", stderr)
    with Progress("scanfuse batch merge") as progress:
        for done in range(5):
            progress.stage("scans", done, 4)
        progress.stage("tiles", 0, 40)
        progress.stage("tiles", 3, 40)  # under a tenth: not shown off a terminal
        progress.stage("tiles", 2, 40)  # counts only move forward
        progress.stage("tiles", 40, 40)
    lines = stderr.getvalue().splitlines()
    assert [line.split(" (")[0] for line in lines] == [
        f"scanfuse batch merge scans [{'#' * (30 * n // 4)}{'.' * (30 - 30 * n // 4)}] {n}/4" for n in range(5)
    ] + [f"scanfuse batch merge tiles [{'.' * 30}] 0/40", f"scanfuse batch merge tiles [{'#' * 30}] 40/40"]


def test_on_a_terminal_the_bar_is_redrawn_in_place(monkeypatch: pytest.MonkeyPatch) -> None:
    stderr = Terminal()
    monkeypatch.setattr("sys.stderr", stderr)
    with Progress("scanfuse resample") as progress:
        for value in (0.0, 0.5, 1.0):
            progress.fraction(value)
    text = stderr.getvalue()
    assert text.startswith("\rscanfuse resample:   0% (") and text.endswith("\n")
    assert text.count("\n") == 1  # one line, rewritten
    assert "\rscanfuse resample: 100% (" in text
