"""Val noise: the standard error of a mean over windows, clustered by agent."""

from __future__ import annotations

import math

import numpy as np
import pytest

from immp_core.data.domains import load_split
from immp_core.merge.significance import (
    agent_clusters,
    clustered_standard_error,
    significant_gain,
)


def test_clustered_standard_error_is_the_cluster_robust_formula() -> None:
    values = np.array([1.0, 2.0, 4.0, 3.0, 0.0])
    clusters = np.array([0, 0, 1, 1, 2])
    residual_sums = np.array([1 + 2 - 4, 4 + 3 - 4, 0 - 2])  # the mean is 2
    expected = math.sqrt(3 / 2 * float(np.square(residual_sums).sum())) / 5
    assert clustered_standard_error(values, clusters) == pytest.approx(expected, rel=1e-12)
    assert clustered_standard_error(values, np.zeros(5, dtype=np.int64)) == math.inf


def test_copies_of_an_agents_windows_are_no_new_evidence() -> None:
    generator = np.random.default_rng(0)
    values, clusters = generator.normal(size=40), np.arange(40)
    once = clustered_standard_error(values, clusters)
    # Every window five times over, as overlapping windows of one agent nearly are:
    # a window-level error would shrink by sqrt(5); the clustered one stays.
    repeated = clustered_standard_error(np.repeat(values, 5), np.repeat(clusters, 5))
    assert abs(repeated - once) < 1e-12
    window_level = np.repeat(values, 5).std(ddof=1) / math.sqrt(200)
    assert window_level < 0.5 * repeated


def test_clusters_are_agents_of_a_recording() -> None:
    val = load_split("zara2", "val")
    clusters = agent_clusters(val)
    assert clusters.max() + 1 == len(
        {(r, e) for r, e in zip(val.recording, val.ego_id, strict=True)}
    )
    assert len(val) > 5 * (clusters.max() + 1)  # many windows per agent
    before = np.full(len(val), 0.5)
    # A uniform gain has no noise: significant however small.
    assert significant_gain(before, before - 1e-4, val)[2]
    # One agent improving a lot while the others worsen a little: not significant.
    after = before + 0.01
    after[clusters == 0] -= 1.0
    gain, error, kept = significant_gain(before, after, val)
    assert gain > 0 and not kept and gain < error


@pytest.mark.parametrize(("errors_of_gain", "kept"), [(0.5, False), (1.5, True)])
def test_a_gain_is_kept_from_one_standard_error_on(errors_of_gain: float, kept: bool) -> None:
    val = load_split("zara2", "val")
    noise = np.random.default_rng(1).normal(scale=0.05, size=len(val))
    noise -= noise.mean()
    # A constant shift of every gain leaves their clustered error as it is.
    error = clustered_standard_error(noise, agent_clusters(val))
    before = np.full(len(val), 0.5)
    gain, measured, significant = significant_gain(
        before, before - noise - errors_of_gain * error, val
    )
    assert measured == pytest.approx(error) and gain == pytest.approx(errors_of_gain * error)
    assert significant is kept
