"""Each pre-merging epoch trains on its own seeded draw of the whole train split."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from immp_core import pretrain
from immp_core.data.domains import load_split
from immp_core.data.samples import SampleSet
from immp_core.epoch_draws import EpochDraws
from immp_core.errors import InvalidParameterError
from immp_core.pool import load_pool


def test_a_draw_is_fresh_per_epoch_and_stage_and_fixed_by_the_seed() -> None:
    draws = EpochDraws.of([100], 30, seed=0)
    first = draws.indices(0, 1)
    assert len(first) == 30 and len(set(first)) == 30 and np.all(np.diff(first) > 0)
    assert first.max() < 100
    np.testing.assert_array_equal(first, EpochDraws.of([100], 30, seed=0).indices(0, 1))
    others = [draws.indices(0, 2), draws.indices(1, 1), EpochDraws.of([100], 30, 1).indices(0, 1)]
    assert all(not np.array_equal(first, other) for other in others)
    # Over the epochs the draws reach much more of the split than one draw holds.
    seen = np.unique(np.concatenate([draws.indices(0, epoch) for epoch in range(1, 13)]))
    assert len(seen) > 90


def test_each_part_draws_as_it_would_alone() -> None:
    pooled = EpochDraws.of([100, 20, 50], 30, seed=4).indices(1, 3)
    alone = [EpochDraws.of([size], 30, seed=4).indices(1, 3) for size in (100, 20, 50)]
    np.testing.assert_array_equal(
        pooled, np.concatenate([alone[0], 100 + alone[1], 120 + alone[2]])
    )
    np.testing.assert_array_equal(alone[1], np.arange(20))  # a smaller part: all of it
    np.testing.assert_array_equal(EpochDraws.of([7], None, 0).indices(0, 1), np.arange(7))


def test_no_samples_per_epoch_is_refused() -> None:
    with pytest.raises(InvalidParameterError, match="samples per epoch must be at least 1"):
        EpochDraws.of([10], 0, seed=0)


def _trained_sets(monkeypatch: pytest.MonkeyPatch) -> list[tuple[SampleSet, Any]]:
    """What `_train_epoch` is handed, epoch after epoch (it still trains)."""
    seen: list[tuple[SampleSet, Any]] = []
    original = pretrain._train_epoch

    def recording(model, stage, train, batch_size, shuffler, optimizer, device, forecasts, *rest):
        seen.append((train, forecasts))
        return original(
            model, stage, train, batch_size, shuffler, optimizer, device, forecasts, *rest
        )

    monkeypatch.setattr(pretrain, "_train_epoch", recording)
    return seen


def _pretrain_hotel(architecture: str, out: Path, *, epochs: int, epoch_samples: int) -> None:
    pretrain.pretrain_domain(
        architecture,
        "hotel",
        out,
        epochs=epochs,
        interval=epochs,
        seed=5,
        config={"hidden": 8},
        batch_size=32,
        epoch_samples=epoch_samples,
        device="cpu",
        progress=False,
    )


def test_pretraining_trains_every_epoch_on_its_draw(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    seen = _trained_sets(monkeypatch)
    _pretrain_hotel("dipp", tmp_path, epochs=3, epoch_samples=50)
    split = load_split("hotel", "train")
    draws = EpochDraws.of([len(split)], 50, seed=5)
    assert len(seen) == 3
    for epoch, (train, _) in enumerate(seen, start=1):
        expected = split.subset(draws.indices(0, epoch))
        np.testing.assert_array_equal(train.ego_past, expected.ego_past)
        np.testing.assert_array_equal(train.neighbor_past, expected.neighbor_past)
    assert not np.array_equal(seen[0][0].ego_past, seen[1][0].ego_past)


def test_drawn_planner_epochs_carry_their_own_samples_forecasts(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    seen = _trained_sets(monkeypatch)
    _pretrain_hotel("gametheoretic", tmp_path, epochs=2, epoch_samples=40)
    planner_epochs = seen[2:]  # the forecaster's two epochs carry nothing
    assert [forecasts is None for _, forecasts in seen[:2]] == [True, True]
    # The planner stage trains with the forecaster frozen: any planner member holds it.
    (member,) = load_pool(tmp_path, selections=["best_ade"]).last_stage_members()
    model = member.build_model()
    for train, forecasts in planner_epochs:
        own = model.frozen_forecasts(
            train, "planner", batch_size=32, max_neighbors=None, device="cpu"
        )
        assert forecasts is not None and own is not None
        np.testing.assert_allclose(forecasts, own, atol=1e-6)
    assert not np.array_equal(planner_epochs[0][0].ego_past, planner_epochs[1][0].ego_past)
