"""Spearman's rho with average ranks, and the per-source sums of IMMP's weights (Fig. 3)."""

from __future__ import annotations

import math

import pytest

from immp_core.experiment.ranking import average_ranks, source_ranking, spearman


def test_tied_values_share_the_mean_of_their_ranks() -> None:
    assert list(average_ranks([3.0, 1.0, 3.0, 2.0])) == [3.5, 1.0, 3.5, 2.0]
    assert list(average_ranks([5.0, 5.0, 5.0])) == [2.0, 2.0, 2.0]


def test_spearman_on_hand_computed_cases() -> None:
    assert spearman([1, 2, 3], [10, 20, 30]) == pytest.approx(1.0)
    assert spearman([1, 2, 3, 4], [0.9, 0.5, 0.4, -2]) == pytest.approx(-1.0)
    # Ranks (1, 2.5, 2.5, 4) vs (1, 2, 3, 4): centred products sum to 4.5, squares to
    # 4.5 and 5, so rho = 4.5 / sqrt(22.5) = sqrt(0.9).
    assert spearman([1, 2, 2, 3], [1, 2, 3, 4]) == pytest.approx(math.sqrt(0.9))
    # Only the order counts, not the values.
    assert spearman([0.01, 100, 5], [1, 3, 2]) == pytest.approx(1.0)


def test_spearman_is_undefined_without_spread_or_pairs() -> None:
    assert spearman([1, 1, 1], [1, 2, 3]) is None
    assert spearman([1], [2]) is None
    with pytest.raises(ValueError, match="paired"):
        spearman([1, 2], [1, 2, 3])


def test_weights_are_summed_per_source_group_and_stage() -> None:
    weights = {
        "a/best_ade": {"ego": 0.2, "surr": 0.1},
        "a/epoch@3": {"ego": 0.1, "surr": 0.0},
        "b/best_ade": {"ego": 0.05, "surr": 0.05},
        "c/best_ade": {"ego": 0.0, "surr": 0.0},
        "c/forecaster/best_ade": {"forecaster/surr": -0.1},
    }
    ranking = source_ranking(weights, {"a": 0.5, "b": 0.6, "c": 0.7}, "planner")
    assert ranking["summed_weights"]["a"] == pytest.approx({"ego": 0.3, "surr": 0.1})
    assert ranking["summed_weights"]["c"] == pytest.approx(
        {"ego": 0.0, "surr": 0.0, "forecaster/surr": -0.1}
    )
    assert ranking["total_weight"] == pytest.approx({"a": 0.4, "b": 0.1, "c": -0.1})
    assert ranking["component_weight"]["planner"] == pytest.approx({"a": 0.4, "b": 0.1, "c": 0.0})
    assert ranking["component_weight"]["forecaster"] == pytest.approx({"c": -0.1})
    # Highest weight on the lowest zero-shot ADE, in order: rho = 1.
    assert ranking["spearman"] == pytest.approx(1.0)
    # Forecaster sums (0, 0, -0.1): ranks (2.5, 2.5, 1) vs (3, 2, 1) -> 1.5 / sqrt(3).
    assert ranking["component_spearman"]["forecaster"] == pytest.approx(1.5 / math.sqrt(3))
    reversed_ade = source_ranking(weights, {"a": 0.7, "b": 0.6, "c": 0.5}, "planner")
    assert reversed_ade["spearman"] == pytest.approx(-1.0)


def test_the_weight_per_member_does_not_count_checkpoints() -> None:
    # The uniform start over a pool where sources hold 3, 2 and 1 distinct checkpoints:
    # the sums rank the sources by their counts, the weight per member cannot rank them.
    uniform = {
        label: {"ego": 1 / 6, "surr": 1 / 6}
        for label in ("a/best_ade", "a/epoch@3", "a/epoch@6", "b/best_ade", "b/epoch@3", "c/x")
    }
    ranking = source_ranking(uniform, {"a": 0.5, "b": 0.6, "c": 0.7}, "planner")
    assert ranking["spearman"] == pytest.approx(1.0)
    assert ranking["weight_per_member"] == pytest.approx({"a": 1 / 3, "b": 1 / 3, "c": 1 / 3})
    assert ranking["spearman_per_member"] is None
    # Learned: c's one checkpoint carries the most weight, a's three the least each.
    learned = {**uniform, "c/x": {"ego": 0.5, "surr": 0.1}}
    learned.update({f"a/{n}": {"ego": 0.1, "surr": 0.05} for n in ("best_ade", "epoch@3")})
    learned["a/epoch@6"] = {"ego": 0.1, "surr": 0.05}
    ranking = source_ranking(learned, {"a": 0.5, "b": 0.6, "c": 0.7}, "planner")
    assert ranking["total_weight"]["a"] == pytest.approx(0.45)
    assert ranking["weight_per_member"] == pytest.approx({"a": 0.15, "b": 1 / 3, "c": 0.6})
    assert ranking["spearman_per_member"] == pytest.approx(-1.0)


def test_the_weight_per_member_averages_each_stage_over_its_own_checkpoints() -> None:
    # GameTheoretic: a source's forecaster checkpoints and planner checkpoints are averaged
    # apart, then added, so two forecasters and one planner count as one of each.
    weights = {
        "a/best_ade": {"ego": 0.2, "surr": 0.2},
        "a/forecaster/best_ade": {"forecaster/surr": 0.3},
        "a/forecaster/epoch@3": {"forecaster/surr": 0.1},
        "b/best_ade": {"ego": 0.1, "surr": 0.1},
        "b/forecaster/best_ade": {"forecaster/surr": 0.1},
    }
    ranking = source_ranking(weights, {"a": 0.5, "b": 0.6}, "planner")
    assert ranking["weight_per_member"] == pytest.approx({"a": 0.4 + 0.2, "b": 0.2 + 0.1})
