"""How far the Fig. 3 reference can be trusted: would another draw of the target rank the
sources' zero-shot planners as its val split does?

The bar asks IMMP's weights summed per source to rank the sources as their zero-shot
target VAL ADE does (Spearman >= 0.7). That reference is itself a measurement, on the few
dozen agents of one val split, and where the sources' planners are close it may not be
reproducible. Three checks of it, none of which chooses anything:

- val against test: Spearman between the sources' zero-shot ADE on val and on the target's
  test split, the later windows of the same target, another real draw of it;
- agent bootstrap: val's agents (recording, ego id) drawn with replacement and the sources
  ranked on each replica. By the bootstrap's principle (the observed split stands for the
  target, a replica for a val split drawn from it), the Spearman between a replica's
  ranking and the observed one estimates how well val's ranking matches the sources' own
  order on the target: a planner-free ceiling on the bar (its median, and how often it
  reaches the bar);
- other builds: Spearman between this pool's zero-shot val ADE and the ones other runs of
  the same recipe recorded (`immp experiment`'s results.json, `source_val_ade`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from immp_core.checkpoints import Checkpoint
from immp_core.data.samples import SampleSet
from immp_core.experiment.ranking import spearman
from immp_core.merge.significance import agent_clusters
from immp_core.merge.validation import plan_errors

# The bar's threshold on the source ranking (issue: Spearman >= 0.7 on THÖR).
RANKING_BAR = 0.7


def zero_shot_errors(
    best_members: Sequence[Checkpoint], samples: SampleSet, device: torch.device | str
) -> dict[str, np.ndarray]:
    """source -> (N,) each window's plan ADE of its best-ADE checkpoint as it is, with the
    batching `evaluate` (and so `zero_shot_val_ade`) uses."""
    return {
        member.meta.domain: plan_errors(
            member.build_model(), samples, batch_size=256, max_neighbors=None, device=device
        )
        for member in best_members
    }


def replica_agreement(
    errors: Mapping[str, np.ndarray], clusters: np.ndarray, draws: int, seed: int
) -> np.ndarray:
    """(draws,) Spearman between the sources' ranking on each agent-bootstrap replica of
    the split and their ranking on the split itself; NaN where a replica ties every source."""
    sources = list(errors)
    groups = int(clusters.max()) + 1
    # Per source and agent the sum of its windows' errors, and each agent's window count.
    sums = np.stack([np.bincount(clusters, weights=errors[s], minlength=groups) for s in sources])
    counts = np.bincount(clusters, minlength=groups).astype(float)
    rng = np.random.default_rng(seed)
    drawn = rng.integers(0, groups, size=(draws, groups))
    multiplicity = np.stack([np.bincount(row, minlength=groups) for row in drawn]).astype(float)
    means = (multiplicity @ sums.T) / (multiplicity @ counts)[:, None]  # (draws, sources)
    observed = list(sums.sum(axis=1) / counts.sum())
    rhos = [spearman(list(replica), observed) for replica in means]
    return np.array([np.nan if rho is None else rho for rho in rhos])


def reference_reliability(
    best_members: Sequence[Checkpoint],
    splits: Mapping[str, SampleSet],
    device: torch.device | str,
    *,
    recorded: Mapping[str, Mapping[str, float]] | None = None,
    draws: int = 1000,
    seed: int = 0,
) -> dict[str, Any]:
    """The three checks of the module docstring for the best-ADE members of a pool on the
    target's "val" and "test" splits; `recorded`: name -> another build's zero-shot val
    ADE per source."""
    val = zero_shot_errors(best_members, splits["val"], device)
    test = zero_shot_errors(best_members, splits["test"], device)
    sources = sorted(val)
    val_ade = {s: float(val[s].mean()) for s in sources}
    test_ade = {s: float(test[s].mean()) for s in sources}
    clusters = agent_clusters(splits["val"])
    rhos = replica_agreement(val, clusters, draws, seed)
    defined = rhos[~np.isnan(rhos)]
    other_builds = {}
    for name, scores in (recorded or {}).items():
        shared = [s for s in sources if s in scores]
        other_builds[name] = spearman([val_ade[s] for s in shared], [scores[s] for s in shared])
    return {
        "val_ade": val_ade,
        "test_ade": test_ade,
        "val_agents": int(clusters.max()) + 1,
        "val_test_spearman": spearman(
            [val_ade[s] for s in sources], [test_ade[s] for s in sources]
        ),
        "replicas": {
            "draws": draws,
            "seed": seed,
            "median_spearman": float(np.median(defined)) if len(defined) else None,
            "share_at_bar": float((defined >= RANKING_BAR).mean()) if len(defined) else None,
        },
        "other_builds_spearman": other_builds,
    }
