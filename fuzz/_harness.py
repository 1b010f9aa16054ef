"""What the fuzz harnesses share: real seed inputs from ingest/samples and the atheris driver.

A harness is ``python fuzz/fuzz_<target>.py [libFuzzer flags] [corpus folders]`` (e.g. ``-max_total_time=20
-timeout=5``); without a corpus folder it fuzzes from its seeds (written to a temporary folder). A crash is
an exception other than the documented ``IngestError`` / ``ValueError``; a hang is an input that runs past
``-timeout``. libFuzzer writes the input to ``crash-*`` / ``timeout-*`` (see ``-artifact_prefix``).
"""

from __future__ import annotations

import logging
import sys
import tempfile
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

STEP = 20  # sample frames are subsampled by this (640x480 -> 32x24) to keep seeds small and executions fast
# atheris instruments a named module's whole package; numba compiles its kernels from their bytecode, which the
# instrumentation's calls would break (a TypingError on atheris' _trace_branch): the compiled kernels stay as written
NOT_INSTRUMENTED = ("ingest._kernels",)


def sample_frames(count: int = 2) -> list[Any]:
    """The first ``count`` frames of the shipped recording, subsampled ``STEP`` times (intrinsics scaled)."""
    import dataclasses

    import numpy as np

    from ingest import DepthFrame, open_source
    from ingest.sample_data import DEFAULT_RECORDING, sample_path

    frames = []
    for frame in open_source("recording", path=sample_path(DEFAULT_RECORDING)):
        if not isinstance(frame, DepthFrame):
            raise TypeError(f"the shipped recording yielded a {type(frame).__name__}, not a DepthFrame")
        K = frame.K.copy()
        K[:2] /= STEP
        depth = np.ascontiguousarray(frame.depth[::STEP, ::STEP])
        frames.append(dataclasses.replace(frame, depth=depth, K=K, confidence=None))
        if len(frames) == count:
            break
    return frames


def main(
    name: str, one_input: Callable[[bytes], None], seeds: Callable[[], Sequence[bytes]], *, instrument: Sequence[str]
) -> None:
    """Fuzz ``one_input`` with atheris; the modules named in ``instrument`` are imported with coverage."""
    import atheris  # type: ignore[import-untyped]

    logging.disable(logging.CRITICAL)  # the readers log damage; that is expected, not news
    warnings.simplefilter("error")  # as in the test suite: a warning on some input is a finding
    with atheris.instrument_imports(include=list(instrument), exclude=list(NOT_INSTRUMENTED)):
        for module in instrument:
            __import__(module)
    argv = list(sys.argv)
    if not any(not arg.startswith("-") for arg in argv[1:]):
        folder = Path(tempfile.mkdtemp(prefix=f"scanfuse-fuzz-{name}-"))
        for number, data in enumerate(seeds()):
            (folder / f"seed-{number}").write_bytes(data)
        argv.append(str(folder))
    atheris.Setup(argv, one_input)
    atheris.Fuzz()
