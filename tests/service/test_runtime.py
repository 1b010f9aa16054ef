"""Process-wide settings the ``scanfuse`` command applies: the malloc arena cap."""

from __future__ import annotations

import platform
import subprocess
import sys

import pytest

from service.runtime import limit_malloc_arenas


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="mallopt's arena limit is glibc's")
def test_the_arena_cap_is_set_in_a_fresh_process_unless_the_environment_sets_it() -> None:
    code = "from service.runtime import limit_malloc_arenas; print(limit_malloc_arenas())"
    fresh = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60)
    assert fresh.stdout.strip() == "True"  # glibc accepted M_ARENA_MAX = 2
    env_set = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60,
        env={"MALLOC_ARENA_MAX": "4", "PATH": "/usr/bin:/bin"},
    )  # fmt: skip
    assert env_set.stdout.strip() == "False"  # the operator's own setting rules


def test_a_bad_arena_count_is_refused() -> None:
    with pytest.raises(ValueError, match="arenas must be >= 1"):
        limit_malloc_arenas(0)
