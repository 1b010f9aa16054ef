"""StationRegistry, the base of the session and job managers: each station sees its own items only."""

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


class Items(StationRegistry[Item]):
    """A manager in miniature: at most ``limit`` items per station, counted and added under the lock."""

    def __init__(self, limit: int) -> None:
        super().__init__(Missing)
        self.limit = limit

    def add(self, item: Item) -> bool:
        with self._lock:
            if len(self.list(station=item.station)) >= self.limit:
                return False
            self._add(item)
            return True

    def forget(self, item_id: str) -> None:
        self._remove(item_id)


def test_an_item_is_visible_to_its_station_only() -> None:
    items = Items(limit=8)
    mine, theirs = Item("1", "alpha"), Item("2", "beta")
    assert items.add(mine) and items.add(theirs)
    assert items.get("1", station="alpha") is mine
    with pytest.raises(Missing, match="'2'"):
        items.get("2", station="alpha")  # another station's looks absent
    with pytest.raises(Missing):
        items.get("3", station="alpha")
    assert items.list(station="alpha") == [mine] and items.list(station="gamma") == []
    items.forget("1")
    items.forget("1")  # forgetting twice is no error
    assert items.all() == [theirs]


def test_its_lock_can_be_held_around_its_own_calls() -> None:
    """A manager counts and inserts under the lock; the calls inside must not wait for themselves."""
    items = Items(limit=1)
    results: list[bool] = []
    worker = threading.Thread(
        target=lambda: results.extend(items.add(Item(str(i), "alpha")) for i in range(3)), daemon=True
    )
    worker.start()
    worker.join(10.0)
    assert results == [True, False, False]
    assert [item.id for item in items.all()] == ["0"]
