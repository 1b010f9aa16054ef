"""StationRegistry, which holds sessions and jobs: each station sees its own items only."""

from __future__ import annotations

import threading
from dataclasses import dataclass

import pytest

from service.registry import StationRegistry


@dataclass
class Item:
    id: str
    station: str


class Missing(KeyError):
    pass


def test_an_item_is_visible_to_its_station_only() -> None:
    registry: StationRegistry[Item] = StationRegistry(Missing)
    mine, theirs = Item("1", "alpha"), Item("2", "beta")
    registry.add(mine)
    registry.add(theirs)
    assert registry.get("1", station="alpha") is mine
    with pytest.raises(Missing, match="'2'"):
        registry.get("2", station="alpha")  # another station's looks absent
    with pytest.raises(Missing):
        registry.get("3", station="alpha")
    assert registry.list(station="alpha") == [mine] and registry.list(station="gamma") == []
    registry.remove("1")
    registry.remove("1")  # removing twice is no error
    assert registry.all() == [theirs]


def test_its_lock_can_be_held_around_its_own_calls() -> None:
    """A manager counts and inserts under the lock; the calls inside must not wait for themselves."""
    registry: StationRegistry[Item] = StationRegistry(Missing)
    finished = threading.Event()

    def count_then_add() -> None:
        with registry.lock:
            if len(registry.list(station="alpha")) < 1:
                registry.add(Item("1", "alpha"))
        finished.set()

    worker = threading.Thread(target=count_then_add, daemon=True)
    worker.start()
    assert finished.wait(10.0)
    assert [item.id for item in registry.all()] == ["1"]
