"""A frozen forecaster's output is computed once per sample set and carried by the batches.

While GameTheoretic's planner trains (pre-merging, the planner stage of a merge, every
fine-tune) its forecaster is frozen, so each neighbour's forecast is a constant of the
sample. The batches carry it instead of every step recomputing it; these tests check that
the carried forecasts are the ones the model computes (with the merged forecaster in a
merge), that loss and gradients do not change, and that the training loops use them.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from immp_core.data.batch import Batch, iterate_batches
from immp_core.data.domains import load_split
from immp_core.data.samples import SampleSet
from immp_core.merge.context import MergeContext, Progress
from immp_core.merge.finetune import finetune
from immp_core.models.gametheoretic import GameTheoretic
from immp_core.pretrain import initial_checkpoint, pretrain_on_samples

CONFIG = {"hidden": 8}
MAX_NEIGHBORS = 3  # below the crowd's neighbourhoods, so batches drop the farther ones


@pytest.fixture(scope="module")
def splits() -> tuple[SampleSet, SampleSet]:
    generator = np.random.default_rng(0)
    train, val = load_split("thor", "train"), load_split("thor", "val")
    return (
        train.subset(np.sort(generator.choice(len(train), 96, replace=False))),
        val.subset(np.sort(generator.choice(len(val), 40, replace=False))),
    )


def trained_forecaster(seed: int) -> GameTheoretic:
    """A GameTheoretic model whose forecaster is not theta_0's zero-headed one."""
    model = initial_checkpoint("gametheoretic", CONFIG, seed=0).build_model()
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, parameter in model.named_parameters():
            if name.startswith("forecaster."):
                parameter.add_(0.3 * torch.randn(parameter.shape, generator=generator))
    assert isinstance(model, GameTheoretic)
    return model


def forecaster_calls(model: GameTheoretic) -> list[int]:
    """A counter of the forecaster's forward calls (its one element)."""
    calls = [0]

    def count(*_: object) -> None:
        calls[0] += 1

    model.forecaster.register_forward_hook(count)
    return calls


@pytest.mark.parametrize("max_neighbors", [None, MAX_NEIGHBORS])
def test_batches_carry_the_forecasts_the_model_computes(splits, max_neighbors):
    train, _ = splits
    model = trained_forecaster(seed=1)
    forecasts = model.frozen_forecasts(
        train, "planner", batch_size=32, max_neighbors=max_neighbors, device="cpu"
    )
    assert forecasts is not None and forecasts.shape == (len(train.neighbor_past), 12, 2)
    shuffled = iterate_batches(
        train,
        24,
        shuffle=True,
        generator=np.random.default_rng(5),
        max_neighbors=max_neighbors,
        neighbor_forecast=forecasts,
    )
    for batch in shuffled:
        assert batch.neighbor_forecast is not None
        real = batch.neighbor_mask
        with torch.no_grad():
            computed = model.forecast(batch)
        # Not trivially equal: the forecasts move off constant velocity.
        assert computed[real].abs().max() > 0.1
        torch.testing.assert_close(batch.neighbor_forecast[real], computed[real], atol=1e-5, rtol=0)


def test_loss_and_gradients_do_not_change(splits):
    train, _ = splits
    model = trained_forecaster(seed=2)
    forecasts = model.frozen_forecasts(
        train, "planner", batch_size=64, max_neighbors=None, device="cpu"
    )
    plain = next(iterate_batches(train, 48))
    carried = next(iterate_batches(train, 48, neighbor_forecast=forecasts))
    results = []
    for batch in (plain, carried):
        model.zero_grad()
        loss = model.loss(batch, "planner")
        loss.backward()
        gradients = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
        results.append((loss.detach(), gradients))
    (loss_plain, grads_plain), (loss_carried, grads_carried) = results
    torch.testing.assert_close(loss_carried, loss_plain, atol=1e-5, rtol=0)
    assert grads_carried.keys() == grads_plain.keys()
    for name, gradient in grads_plain.items():
        torch.testing.assert_close(grads_carried[name], gradient, atol=1e-5, rtol=0)


def test_only_the_planner_stage_of_gametheoretic_reads_frozen_forecasts(splits):
    train, _ = splits
    model = trained_forecaster(seed=3)
    arguments = {"batch_size": 32, "max_neighbors": None, "device": "cpu"}
    assert model.frozen_forecasts(train, "forecaster", **arguments) is None
    dipp = initial_checkpoint("dipp", CONFIG, seed=0).build_model()
    assert dipp.frozen_forecasts(train, "planner", **arguments) is None


def test_finetune_runs_the_forecaster_once_per_split(splits):
    train, val = splits
    model = trained_forecaster(seed=4)
    calls = forecaster_calls(model)
    batches = -(-len(train) // 32) + -(-len(val) // 32)
    finetune(model, train, val, epochs=3, lr=1e-3, patience=3, batch_size=32)
    # Once over train and val for the forecasts; never again in the 3 epochs.
    assert calls[0] == batches


def test_pretraining_epochs_of_the_planner_run_no_forecaster(splits, tmp_path, monkeypatch):
    train, val = splits
    calls = [0]
    original = GameTheoretic.forecast

    def counting(self: GameTheoretic, batch: Batch) -> torch.Tensor:
        calls[0] += 1
        return original(self, batch)

    monkeypatch.setattr(GameTheoretic, "forecast", counting)
    counts = []
    for planner_epochs in (1, 3):
        calls[0] = 0
        pretrain_on_samples(
            "gametheoretic",
            "thor",
            train,
            val,
            tmp_path / f"pool-{planner_epochs}",
            epochs=1,
            interval=1,
            seed=0,
            config=CONFIG,
            batch_size=32,
            progress=False,
            stage_epochs={"planner": planner_epochs},
        )
        counts.append(calls[0])
    # More planner epochs, the same forecaster calls: the planner stage reads its forecasts.
    assert counts[0] == counts[1]


def test_a_merge_forecasts_with_the_merged_forecaster(splits):
    train, val = splits
    theta0 = initial_checkpoint("gametheoretic", CONFIG, seed=0)
    merged = trained_forecaster(seed=6)
    earlier = {
        name: tensor.detach().clone()
        for name, tensor in merged.state_dict().items()
        if name.startswith("forecaster.")
    }
    context = MergeContext(
        theta0=theta0,
        members=[],
        labels=[],
        model=theta0.build_model(),
        train=train,
        val=val,
        device=torch.device("cpu"),
        progress=Progress(None, None),
        batch_size=32,
        max_neighbors=MAX_NEIGHBORS,
        seed=0,
        stage="planner",
        earlier=earlier,
    )
    arguments = {"batch_size": 32, "max_neighbors": MAX_NEIGHBORS, "device": "cpu"}
    expected = merged.frozen_forecasts(train, "planner", **arguments)
    own = theta0.build_model().frozen_forecasts(train, "planner", **arguments)
    assert context.train_forecasts is not None and expected is not None and own is not None
    np.testing.assert_allclose(context.train_forecasts, expected, atol=1e-5)
    # theta_0's forecaster would forecast otherwise: the test tells the two apart.
    assert np.abs(own - expected).max() > 0.1
    batch = next(context.train_batches(epoch=1))
    assert batch.neighbor_forecast is not None
    parameters = {name: theta0.state[name] for name in context.parameter_names}
    calls = forecaster_calls(context.model)
    context.val_score(parameters)
    after_first = calls[0]  # the val forecasts, computed once
    context.val_score(parameters)
    assert after_first == -(-len(val) // 32) and calls[0] == after_first
    with_forecasts = context.loss_with(parameters, batch)
    batch.neighbor_forecast = None
    torch.testing.assert_close(
        with_forecasts, context.loss_with(parameters, batch), atol=1e-5, rtol=0
    )
