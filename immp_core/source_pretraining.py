"""Pre-merging several source domains into one pool: one after another, or N at once.

With `jobs` > 1 each domain trains in a worker process of its own (`immp_core.processes`,
the torch threads shared out), the largest train split first so the longest run starts
soonest. A worker hands its members back instead of writing them, and this process writes
each domain into the pool as it finishes, the same `add_members` call a run in turn makes,
so the pool gets the files and manifest it would get from the domains pre-merged in turn
at the workers' thread count, and no two processes ever write the manifest.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from immp_core.checkpoints import Checkpoint
from immp_core.data.domains import sources_for
from immp_core.pool import add_members, write_theta0
from immp_core.pretrain import (
    MemberCollector,
    initial_checkpoint,
    pretrain_domain,
    source_train_split,
)
from immp_core.processes import map_in_processes


@dataclass(frozen=True)
class _DomainTask:
    architecture: str
    domain: str
    options: dict[str, Any]  # pretrain_domain's keyword arguments


def _pretrained_members(task: _DomainTask) -> tuple[str, list[Checkpoint], dict[str, Any]]:
    collector = MemberCollector()
    pretrain_domain(task.architecture, task.domain, collector, **task.options)
    return task.domain, collector.members, collector.trained_with


def pretrain_domains(
    architecture: str,
    domains: list[str],
    out_dir: str | Path,
    *,
    jobs: int = 1,
    **options: Any,
) -> dict[str, list[Path]]:
    """`pretrain_domain(architecture, domain, out_dir, **options)` for each domain, all
    into one pool, `jobs` at a time; the files written per domain, theta_0 first."""
    if jobs == 1 or len(domains) < 2:
        return {
            domain: pretrain_domain(architecture, domain, out_dir, **options) for domain in domains
        }
    # Refuse a pool of another theta_0 (and an unknown domain) before any worker starts.
    theta0_path = write_theta0(
        out_dir,
        initial_checkpoint(architecture, options.get("config"), options["seed"]),
    )
    sizes = {domain: len(source_train_split(domain)) for domain in domains}
    quiet = {**options, "progress": False}  # bars of several processes would interleave
    tasks = [
        _DomainTask(architecture, domain, quiet)
        for domain in sorted(domains, key=lambda d: -sizes[d])
    ]
    written: dict[str, list[Path]] = {}
    for domain, members, trained_with in map_in_processes(_pretrained_members, tasks, jobs):
        written[domain] = [theta0_path, *add_members(out_dir, members, trained_with=trained_with)]
        if options.get("progress", True):
            print(f"{domain}: pre-merged ({len(written)} of {len(domains)} domains)", flush=True)
    return {domain: written[domain] for domain in domains}


def pretrain_sources(
    architecture: str, target: str, out_dir: str | Path, *, jobs: int = 1, **options: Any
) -> dict[str, list[Path]]:
    """`pretrain_domains` for every source of `target`."""
    return pretrain_domains(architecture, sources_for(target), out_dir, jobs=jobs, **options)
