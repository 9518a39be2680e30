"""Whether a gain on the target val split is larger than that split's noise.

A split's windows are not independent draws: an agent's consecutive windows overlap in
time and share its gait, so a val split of 1,700 windows may hold only a few dozen
agents. The standard error of a mean over windows is therefore clustered by agent (the
recording and the ego's id): the spread of per-agent sums of deviations, not of single
windows, which would take every overlapping window for a new draw and call small gains
certain (README, "The fine-tune's acceptance").
"""

from __future__ import annotations

import math

import numpy as np

from immp_core.data.samples import SampleSet

# A fine-tune is kept only when its val gain is at least this many clustered standard
# errors: the one-standard-error rule of model selection (prefer the simpler model, here
# the start, unless the other wins by more than the noise of the comparison).
SIGNIFICANT_STANDARD_ERRORS = 1.0


def agent_clusters(samples: SampleSet) -> np.ndarray:
    """(N,) an index per distinct (recording, ego id) of `samples`."""
    keys = np.stack([samples.recording.astype(np.int64), samples.ego_id.astype(np.int64)], 1)
    _, inverse = np.unique(keys, axis=0, return_inverse=True)
    return inverse.reshape(-1)


def clustered_standard_error(values: np.ndarray, clusters: np.ndarray) -> float:
    """Cluster-robust standard error of `values.mean()` (inf with fewer than 2 clusters)."""
    count = len(values)
    groups = int(clusters.max()) + 1 if count else 0
    if groups < 2:
        return math.inf
    sums = np.bincount(clusters, weights=values - values.mean(), minlength=groups)
    return math.sqrt(groups / (groups - 1) * float(np.square(sums).sum())) / count


def significant_gain(
    before: np.ndarray, after: np.ndarray, samples: SampleSet
) -> tuple[float, float, bool]:
    """(mean gain of `after` over `before`, its clustered standard error, whether the gain
    is at least `SIGNIFICANT_STANDARD_ERRORS` of them); per-window errors on `samples`."""
    gains = np.asarray(before, np.float64) - np.asarray(after, np.float64)
    error = clustered_standard_error(gains, agent_clusters(samples))
    gain = float(gains.mean())
    return gain, error, gain > 0 and gain >= SIGNIFICANT_STANDARD_ERRORS * error
