"""What the benchmarks print about the machine they ran on (imported by the scripts: benchmarks/ is on sys.path)."""

from __future__ import annotations

import os
import platform
import re
from pathlib import Path

import numpy as np


def cpu_name() -> str:
    """The CPU model from /proc/cpuinfo (Linux), else what ``platform`` knows, else "unknown CPU"."""
    try:
        cpuinfo = Path("/proc/cpuinfo").read_text()
    except OSError:
        cpuinfo = ""
    model = re.search(r"^model name\s*:\s*(.+)$", cpuinfo, flags=re.MULTILINE)
    if model:
        return model.group(1).strip()
    return platform.processor() or platform.machine() or "unknown CPU"


def machine() -> str:
    """CPU model, core count, Python and numpy versions, for a benchmark's header line."""
    return f"{cpu_name()}, {os.cpu_count()} cores, Python {platform.python_version()}, numpy {np.__version__}"
