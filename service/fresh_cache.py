"""In-memory copies of metadata rows that are dropped at once when this process writes.

An entry is served while nothing was written through the same store object since it was
read (revoking a token, moving an alias, naming a version: `MetadataStore.writes`) and
for at most `ttl_seconds`, which bounds how long a write made by another process (the
CLI, another replica) can go unseen. A key is read by one thread at a time: requests that
miss it while it is being read wait for that read instead of each reading the database.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from typing import Generic, TypeVar

from service.stores.metadata import MetadataStore

KeyT = TypeVar("KeyT")
ValueT = TypeVar("ValueT")


class FreshCache(Generic[KeyT, ValueT]):
    def __init__(self, store: MetadataStore, ttl_seconds: float, capacity: int) -> None:
        self._store = store
        self._ttl = ttl_seconds
        self._capacity = capacity
        self._entries: OrderedDict[KeyT, tuple[ValueT, int, float]] = OrderedDict()
        self._lock = threading.Lock()
        self._reading: dict[KeyT, threading.Lock] = {}  # a lock per key being read

    def get(self, key: KeyT) -> ValueT | None:
        """The cached value, if it is still fresh."""
        with self._lock:
            entry = self._entries.get(key)
            if entry is None:
                return None
            value, writes, read_at = entry
            if writes != self._store.writes or time.monotonic() - read_at > self._ttl:
                del self._entries[key]
                return None
            return value

    def load(self, key: KeyT, read: Callable[[], ValueT | None]) -> ValueT | None:
        """The cached value, else `read()` (kept unless it is None); concurrent misses of
        one key share one read."""
        value = self.get(key)
        if value is not None:
            return value
        with self._lock:
            reading = self._reading.setdefault(key, threading.Lock())
        try:
            with reading:
                value = self.get(key)  # read by the thread this one waited for
                if value is None:
                    value = self._read(key, read)
        finally:
            with self._lock:
                if self._reading.get(key) is reading and not reading.locked():
                    del self._reading[key]
        return value

    def _read(self, key: KeyT, read: Callable[[], ValueT | None]) -> ValueT | None:
        # Counted before the read: a write that commits during it makes the entry stale.
        writes, read_at = self._store.writes, time.monotonic()
        value = read()
        if value is not None:
            with self._lock:
                self._entries[key] = (value, writes, read_at)
                while len(self._entries) > self._capacity:
                    self._entries.popitem(last=False)
        return value
