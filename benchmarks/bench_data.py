"""Time to build every shipped domain from raw files and to reload it from the cache.

Both are printed as ratios against reading the raw files alone, measured in the same run.
Usage: python benchmarks/bench_data.py
"""

from __future__ import annotations

import os
import tempfile
import time

from immp_core.data.domains import data_root, domain_names, get_domain, load_domain


def _read_raw() -> int:
    rows = 0
    seen: set[str] = set()
    for name in domain_names():
        domain = get_domain(name)
        for path in sorted(domain.all_files() - seen):
            seen.add(path)
            rows += sum(len(tracks) for tracks in domain.reader(data_root() / path))
    return rows


def _timed(fn: object) -> float:
    start = time.perf_counter()
    fn()  # type: ignore[operator]
    return time.perf_counter() - start


def main() -> None:
    with tempfile.TemporaryDirectory() as cache_dir:
        os.environ["IMMP_CACHE_DIR"] = cache_dir
        raw = _timed(_read_raw)
        build = _timed(lambda: [load_domain(name) for name in domain_names()])
        reload = _timed(lambda: [load_domain(name) for name in domain_names()])
    samples = sum(len(s) for name in domain_names() for s in load_domain(name).values())
    print(f"domains: {len(domain_names())}, samples (all splits): {samples}")
    print(f"read raw files only : {raw:8.2f} s  (1.00x)")
    print(f"build all from raw  : {build:8.2f} s  ({build / raw:6.2f}x raw read)")
    print(f"reload from cache   : {reload:8.2f} s  ({reload / raw:6.2f}x raw read)")


if __name__ == "__main__":
    main()
