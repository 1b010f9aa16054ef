"""Viewers of an unchanged cloud share one rendering (service.api.routes.cloud.RenderedClouds)."""

from __future__ import annotations

import gc
import threading
import time

import pytest

from service.api.routes.cloud import RenderedClouds


class Owner:
    """Stands for a session: anything a weak reference can point at, hashable or not (sessions are not)."""

    __hash__ = None  # type: ignore[assignment]


def test_concurrent_reads_of_one_version_render_once_and_a_new_version_renders_again() -> None:
    cache, owner, renders = RenderedClouds(), Owner(), []

    def render(tag: bytes) -> tuple[bytes, str, dict[str, str]]:
        renders.append(tag)
        time.sleep(0.2)  # long enough for every reader to arrive while the first renders
        return tag, "application/json", {}

    answers: list[bytes] = []
    readers = [
        threading.Thread(
            target=lambda: answers.append(cache.get(owner, ("json", 1), (5, 0, 100), lambda: render(b"v5"))[0])
        )
        for _ in range(8)
    ]
    for reader in readers:
        reader.start()
    for reader in readers:
        reader.join()
    assert answers == [b"v5"] * 8 and renders == [b"v5"]
    assert cache.get(owner, ("json", 1), (5, 0, 100), lambda: render(b"again"))[0] == b"v5"
    assert cache.get(owner, ("json", 1), (6, 1, 120), lambda: render(b"v6"))[0] == b"v6"  # a frame fused since
    assert cache.get(owner, ("bin", 1), (6, 1, 120), lambda: render(b"bin"))[0] == b"bin"  # another rendering
    other: Owner | None = Owner()
    assert cache.get(other, ("json", 1), (6, 1, 120), lambda: render(b"other"))[0] == b"other"  # another session
    assert len(cache) == 2
    assert renders == [b"v5", b"v6", b"bin", b"other"]
    other = None  # that session is gone
    gc.collect()
    assert len(cache) == 1  # only the session still alive has renderings kept


def test_a_renderer_that_fails_keeps_nothing_and_the_next_read_renders() -> None:
    cache, owner = RenderedClouds(), Owner()

    def fail() -> tuple[bytes, str, dict[str, str]]:
        raise MemoryError("no room")

    with pytest.raises(MemoryError, match="no room"):
        cache.get(owner, "json", 1, fail)
    assert cache.get(owner, "json", 1, lambda: (b"ok", "application/json", {}))[0] == b"ok"


def test_beyond_the_byte_budget_the_least_recently_used_rendering_is_dropped() -> None:
    cache, owner, renders = RenderedClouds(kept_bytes=10), Owner(), []

    def render(tag: bytes) -> tuple[bytes, str, dict[str, str]]:
        renders.append(tag)
        return tag * 6, "application/octet-stream", {}

    assert cache.get(owner, "a", 1, lambda: render(b"a"))[0] == b"aaaaaa" and cache.bytes_kept == 6
    assert cache.get(owner, "b", 1, lambda: render(b"b"))[0] == b"bbbbbb"
    assert cache.bytes_kept == 6  # 12 bytes would exceed 10: "a", used least recently, went
    assert cache.get(owner, "b", 1, lambda: render(b"again"))[0] == b"bbbbbb"  # "b" is kept
    assert cache.get(owner, "a", 1, lambda: render(b"a"))[0] == b"aaaaaa"  # "a" is rendered again
    assert renders == [b"a", b"b", b"a"] and cache.bytes_kept == 6
    big = RenderedClouds(kept_bytes=3)  # a rendering larger than the budget is still answered, kept alone
    assert big.get(owner, "a", 1, lambda: render(b"x"))[0] == b"xxxxxx" and big.bytes_kept == 6
