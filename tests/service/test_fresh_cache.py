"""The fresh cache of metadata rows: concurrent misses of one key share one read."""

from __future__ import annotations

import threading
import time
from pathlib import Path

from service import schema
from service.auth import create_token
from service.fresh_cache import FreshCache
from service.settings import Settings
from service.stores.metadata import metadata_store_for_url
from service.stores.records import Role
from service.stores.sql import create_sql_engine


def _store(tmp_path: Path):
    settings = Settings(state_dir=tmp_path)
    engine = create_sql_engine(settings.db_url)
    schema.upgrade(engine)
    engine.dispose()
    return metadata_store_for_url(settings.db_url)


def test_concurrent_misses_of_one_key_read_it_once(tmp_path: Path) -> None:
    cache: FreshCache[str, str] = FreshCache(_store(tmp_path), ttl_seconds=60, capacity=8)
    reads: list[str] = []
    started = threading.Barrier(8)

    def read(key: str) -> str:
        reads.append(key)
        time.sleep(0.2)  # a slow database round trip: the other threads miss meanwhile
        return f"row of {key}"

    results: list[str | None] = []

    def request(key: str) -> None:
        started.wait()
        results.append(cache.load(key, lambda: read(key)))

    threads = [threading.Thread(target=request, args=("a",)) for _ in range(6)]
    threads += [threading.Thread(target=request, args=("b",)) for _ in range(2)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert sorted(reads) == ["a", "b"]
    assert sorted(results) == ["row of a"] * 6 + ["row of b"] * 2
    assert cache._reading == {}  # no lock left behind


def test_a_key_is_read_again_once_it_is_stale(tmp_path: Path) -> None:
    store = _store(tmp_path)
    cache: FreshCache[str, int] = FreshCache(store, ttl_seconds=60, capacity=8)
    reads = iter(range(1, 10))
    assert cache.load("k", lambda: next(reads)) == 1
    assert cache.load("k", lambda: next(reads)) == 1
    create_token(store, "someone", Role.USER)  # a write through this store object
    assert cache.load("k", lambda: next(reads)) == 2
