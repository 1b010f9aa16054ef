"""Things the server holds by id (sessions, jobs), each visible only to the station that created it."""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Generic, Protocol, TypeVar


class Owned(Protocol):
    @property
    def id(self) -> str: ...

    @property
    def station(self) -> str: ...


T = TypeVar("T", bound=Owned)


class StationRegistry(Generic[T]):
    """Items by id under one lock; the base of the session and job managers, whose ``get`` and ``list`` these are.

    ``_lock`` is reentrant, so that a subclass holding it for a change of its own (a count and an insert, a
    state and a removal) can call these methods inside.
    """

    def __init__(self, not_found: Callable[[str], Exception]) -> None:
        self._lock = threading.RLock()
        self._by_id: dict[str, T] = {}  # read and changed with ``_lock`` held
        self._not_found = not_found

    def get(self, item_id: str, *, station: str) -> T:
        """The item, if ``station`` owns it; otherwise the ``not_found`` error (another station's looks absent)."""
        with self._lock:
            item = self._by_id.get(item_id)
        if item is None or item.station != station:
            raise self._not_found(item_id)
        return item

    def all(self) -> list[T]:
        """Every station's items."""
        with self._lock:
            return list(self._by_id.values())

    def _add(self, item: T) -> None:
        with self._lock:
            self._by_id[item.id] = item

    def _remove(self, item_id: str) -> None:
        with self._lock:
            self._by_id.pop(item_id, None)

    def list(self, *, station: str) -> list[T]:  # last: the name shadows ``list`` in the annotations below it
        """The items ``station`` owns."""
        with self._lock:
            return [item for item in self._by_id.values() if item.station == station]
