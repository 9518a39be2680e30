"""Backbones on a real ETH-UCY slice: module groups, shapes, masking, stages, empty scenes."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from immp_core.baselines.constant_velocity import constant_velocity_plan
from immp_core.data.batch import Batch, collate
from immp_core.data.samples import SampleSet, build_samples
from immp_core.data.tracks import Tracks, to_grid
from immp_core.errors import UnknownNameError
from immp_core.models import dipp, dtpp, gametheoretic
from immp_core.models.base import ModuleGroup, Planner
from immp_core.models.layers import MaskedHistoryEncoder
from immp_core.models.registry import architectures, build

ZARA01 = Path(__file__).resolve().parents[1] / "data/eth_ucy/files/crowds_zara01_train.txt"
SMALL = {"hidden": 16}
GROUP_TABLES = {
    "gametheoretic": gametheoretic._GROUPS,
    "dipp": dipp._GROUPS,
    "dtpp": dtpp._GROUPS,
}
BACKBONES = list(GROUP_TABLES)


@pytest.fixture(scope="module")
def samples() -> SampleSet:
    """The first ~1000 frames of zara01 (frame step 10 = 0.4 s)."""
    raw = np.loadtxt(ZARA01)
    raw = raw[raw[:, 0] < raw[0, 0] + 1000]
    ids, times = raw[:, 1].astype(np.int64), raw[:, 0] * 0.04
    tracks = Tracks(ids, times, raw[:, 2], raw[:, 3], source="zara01")
    return build_samples([to_grid(tracks)])


@pytest.fixture(scope="module")
def batch(samples: SampleSet) -> Batch:
    """Samples with gaps: an ego with an absent past step and neighbours with absent steps."""
    counts = samples.neighbor_counts
    gappy_ego = np.flatnonzero(~samples.ego_past_mask.all(1) & (counts > 0))
    offsets = samples.neighbor_offsets
    partial = np.array(
        [
            i
            for i in range(len(samples))
            if counts[i] > 1 and not samples.neighbor_past_mask[offsets[i] : offsets[i + 1]].all()
        ]
    )
    chosen = np.unique(np.concatenate([gappy_ego[:3], partial[:5], [0, 1]]))
    assert len(gappy_ego) and len(partial)
    return collate(samples, chosen)


def random_model(name: str) -> Planner:
    """A small model with every weight random: heads start at zero, masking must hold anyway."""
    torch.manual_seed(0)
    model = build(name, SMALL)
    with torch.no_grad():
        for parameter in model.parameters():
            parameter.normal_(0.0, 0.3)
    return model.eval()


def with_padding(batch: Batch, extra: int) -> Batch:
    """The same batch with `extra` more padded (all-absent) neighbour slots, junk inside."""

    def grow(tensor: torch.Tensor, fill: float | bool) -> torch.Tensor:
        shape = (tensor.shape[0], extra, *tensor.shape[2:])
        return torch.cat([tensor, torch.full(shape, fill, dtype=tensor.dtype)], dim=1)

    return replace(
        batch,
        neighbor_past=grow(batch.neighbor_past, 7.0),
        neighbor_past_mask=grow(batch.neighbor_past_mask, False),
        neighbor_future=grow(batch.neighbor_future, -3.0),
        neighbor_future_mask=grow(batch.neighbor_future_mask, False),
    )


def test_registry_knows_every_backbone():
    assert set(BACKBONES) <= set(architectures())
    with pytest.raises(UnknownNameError):
        build("no-such-planner")


@pytest.mark.parametrize("name", BACKBONES)
def test_imitation_loss_is_a_checked_config_choice(name: str, batch: Batch):
    stage = build(name).stages[-1]
    losses = {}
    for choice in ("displacement", "mse"):
        torch.manual_seed(0)
        with torch.no_grad():
            losses[choice] = float(build(name, {"imitation_loss": choice}).loss(batch, stage))
    assert all(math.isfinite(value) for value in losses.values())
    assert losses["displacement"] != pytest.approx(losses["mse"])
    with pytest.raises(UnknownNameError, match="imitation_loss must be one of"):
        build(name, {"imitation_loss": "huber"})


@pytest.mark.parametrize("name", BACKBONES)
def test_every_parameter_in_exactly_one_group(name: str):
    model = build(name)
    prefixes = GROUP_TABLES[name]
    for parameter in model.state_dict():
        assert sum(parameter.startswith(p) for p in prefixes) == 1, parameter
    groups = model.module_groups()
    assert set(groups.values()) == set(ModuleGroup)  # each group holds something
    with pytest.raises(UnknownNameError):
        model.module_group("not.a.parameter")


def test_gametheoretic_group_map():
    groups = build("gametheoretic").module_groups()
    forecaster = {g for n, g in groups.items() if n.startswith("forecaster.")}
    assert forecaster == {ModuleGroup.SURR, ModuleGroup.INTER, ModuleGroup.ELSE}
    assert groups["forecaster.encoder.lstm.weight_hh_l0"] is ModuleGroup.SURR
    assert groups["forecaster.attention.query.weight"] is ModuleGroup.INTER
    assert groups["planner.ego_encoder.lstm.weight_ih_l0"] is ModuleGroup.EGO
    assert groups["planner.surr_forecast_encoder.weight_hh_l0"] is ModuleGroup.SURR
    assert groups["planner.attention.key.bias"] is ModuleGroup.INTER
    assert groups["planner.head.weight"] is ModuleGroup.ELSE


def test_dipp_group_map():
    groups = build("dipp").module_groups()
    assert groups["ego_encoder.lstm.weight_ih_l0"] is ModuleGroup.EGO
    assert groups["agent_encoder.lstm.weight_ih_l0"] is ModuleGroup.SURR
    assert all(g is ModuleGroup.INTER for n, g in groups.items() if n.startswith("interaction."))
    assert groups["prediction_decoder.2.weight"] is ModuleGroup.ELSE


def test_gametheoretic_stages_partition_the_parameters():
    model = build("gametheoretic", SMALL)
    forecaster = set(model.stage_parameters("forecaster"))
    planner = set(model.stage_parameters("planner"))
    assert forecaster and planner and not forecaster & planner
    assert forecaster | planner == set(dict(model.named_parameters()))
    with pytest.raises(UnknownNameError):
        model.stage_parameters("critic")


@pytest.mark.parametrize("name", BACKBONES)
def test_untrained_planners_plan_like_constant_velocity(name: str, batch: Batch):
    plan = build(name, SMALL)(batch)
    torch.testing.assert_close(plan, constant_velocity_plan(batch))


@pytest.mark.parametrize("name", BACKBONES)
def test_forward_shapes(name: str, batch: Batch):
    model = random_model(name)
    plan = model(batch)
    assert plan.shape == (len(batch), 12, 2)
    assert torch.isfinite(plan).all()
    for stage in model.stages:
        assert torch.isfinite(model.loss(batch, stage))


def test_forecast_shape(batch: Batch):
    model = gametheoretic.GameTheoretic(gametheoretic.GameTheoreticConfig(hidden=16))
    forecast = model.forecast(batch)
    assert forecast.shape == (*batch.neighbor_past.shape[:2], 12, 2)


@pytest.mark.parametrize("name", BACKBONES)
def test_padded_neighbours_change_nothing(name: str, batch: Batch):
    model = random_model(name)
    with torch.no_grad():
        plan = model(batch)
        padded = model(with_padding(batch, 3))
    # float32 rounding only: plans reach ~12 m, where 1e-5 is a few ulps. DTPP's plan
    # weighs 25 leaves by softmax(-cost), and the random cost's rounding moves the weights.
    tolerance = 1e-4 if name == "dtpp" else 1e-5
    torch.testing.assert_close(padded, plan, atol=tolerance, rtol=2e-6)


@pytest.mark.parametrize("name", BACKBONES)
def test_masked_out_points_and_targets_change_nothing(name: str, batch: Batch):
    model = random_model(name)
    junk = replace(
        batch,
        ego_past=torch.where(batch.ego_past_mask[..., None], batch.ego_past, 50.0),
        neighbor_past=torch.where(batch.neighbor_past_mask[..., None], batch.neighbor_past, -80.0),
        # Targets are never model inputs: scrambling them must not move the plan.
        ego_future=torch.randn_like(batch.ego_future),
        neighbor_future=torch.randn_like(batch.neighbor_future),
    )
    with torch.no_grad():
        torch.testing.assert_close(model(junk), model(batch), atol=1e-6, rtol=0)
        # ... while a present point does.
        shifted = batch.neighbor_past + 0.5 * batch.neighbor_past_mask[..., None]
        moved = replace(batch, neighbor_past=shifted)
        assert not torch.allclose(model(moved), model(batch), atol=1e-4)


def test_history_encoder_reads_the_latest_steps():
    # Front padding: only the last three steps exist. A packing flaw would read the
    # first three (absent) steps and ignore a change to the last one.
    torch.manual_seed(0)
    encoder = MaskedHistoryEncoder(8)
    points = torch.zeros(1, 8, 2)
    points[0, 5:, 0] = torch.tensor([0.0, 0.4, 0.8])
    mask = torch.zeros(1, 8, dtype=torch.bool)
    mask[0, 5:] = True
    moved = points.clone()
    moved[0, 7, 0] = 1.5
    assert not torch.allclose(encoder(points, mask), encoder(moved, mask))


def test_planner_stage_leaves_the_forecaster_alone(batch: Batch):
    torch.manual_seed(0)
    model = build("gametheoretic", SMALL)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    names = set(model.stage_parameters("planner"))
    optimizer = torch.optim.Adam([p for n, p in model.named_parameters() if n in names], lr=1e-2)
    for _ in range(2):
        optimizer.zero_grad()
        model.loss(batch, "planner").backward()
        optimizer.step()
    for name, parameter in model.named_parameters():
        if name.startswith("forecaster."):
            assert parameter.grad is None, name
            assert torch.equal(parameter, before[name]), name
    assert not torch.equal(model.state_dict()["planner.head.weight"], before["planner.head.weight"])


def test_forecaster_stage_trains_the_forecaster(batch: Batch):
    model = build("gametheoretic", SMALL)
    model.loss(batch, "forecaster").backward()
    grads = {n: p.grad for n, p in model.named_parameters()}
    assert all(grads[n] is not None for n in model.stage_parameters("forecaster"))
    assert all(grads[n] is None for n in model.stage_parameters("planner"))


@pytest.mark.parametrize("name", BACKBONES)
def test_zero_neighbours_give_finite_plans_and_gradients(name: str, samples: SampleSet):
    # Keep four egos and drop every neighbour row: collate pads each to one absent slot.
    egos = samples.subset(np.arange(4))
    alone = replace(
        egos,
        neighbor_offsets=np.zeros(5, dtype=np.int64),
        neighbor_past=egos.neighbor_past[:0],
        neighbor_past_mask=egos.neighbor_past_mask[:0],
        neighbor_future=egos.neighbor_future[:0],
        neighbor_future_mask=egos.neighbor_future_mask[:0],
    )
    batch = collate(alone, np.arange(4))
    assert not batch.neighbor_mask.any()
    model = random_model(name)
    for stage in model.stages:
        model.zero_grad()
        loss = model.loss(batch, stage)
        loss.backward()
        assert torch.isfinite(loss)
        assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
    assert torch.isfinite(model(batch)).all()
