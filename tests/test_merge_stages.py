"""Stage-wise merging, for every registered backbone: each merge weight learns on its stage's loss.

The members' task vectors are noise on every tensor their stage trained (a planner
checkpoint also carries the forecaster it was trained with), so every weight scales a
non-zero task vector. A weight that still gets no gradient from the loss of the stage
that owns its tensors is a weight the merge can never learn, as the forecaster half of
the GameTheoretic weights was when one planner loss trained them all.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from immp_core.checkpoints import Checkpoint, CheckpointMeta
from immp_core.data.batch import collate
from immp_core.data.domains import load_split
from immp_core.merge.context import MergeContext, Progress
from immp_core.merge.stages import merge_stages
from immp_core.merge.task_vectors import GRANULARITIES
from immp_core.models.registry import architectures, build
from immp_core.pretrain import initial_checkpoint


@pytest.fixture(scope="module")
def target():
    generator = np.random.default_rng(0)
    train, val = load_split("thor", "train"), load_split("thor", "val")
    return (
        train.subset(np.sort(generator.choice(len(train), 48, replace=False))),
        val.subset(np.sort(generator.choice(len(val), 32, replace=False))),
    )


def stage_members(theta0: Checkpoint, seed: int) -> list[Checkpoint]:
    """Two members per stage, moved on every tensor of that stage and of the earlier ones."""
    model = build(theta0.architecture, theta0.config)
    generator = torch.Generator().manual_seed(seed)
    members = []
    for position, stage in enumerate(model.stages):
        trained = {n for s in model.stages[: position + 1] for n in model.stage_parameters(s)}
        for domain in ("src-a", "src-b"):
            state = {
                name: tensor + 0.05 * torch.randn(tensor.shape, generator=generator)
                if name in trained
                else tensor.clone()
                for name, tensor in theta0.state.items()
            }
            meta = CheckpointMeta(stage, domain, "best_ade", None, {}, theta0.meta.theta0_sha256)
            members.append(Checkpoint(theta0.architecture, theta0.config, meta, state))
    return members


def stage_contexts(theta0, members, target) -> list[MergeContext]:
    """The contexts `run_merge` builds, earlier stages fixed at theta_0."""
    model = theta0.build_model()
    return [
        MergeContext(
            theta0=theta0,
            members=stage.members,
            labels=stage.labels,
            model=model,
            train=target[0],
            val=target[1],
            device=torch.device("cpu"),
            progress=Progress(None, None),
            batch_size=32,
            max_neighbors=None,
            seed=0,
            stage=stage.name,
        )
        for stage in merge_stages(model, members)
    ]


def owner_loss_gradients(theta0, merged_state, stage, batch) -> dict[str, torch.Tensor]:
    """d(stage's own loss)/d(tensor) of a plain model holding the merged state."""
    model = theta0.build_model()
    model.load_state_dict(merged_state)
    model.loss(batch, stage).backward()
    return {
        name: p.grad if p.grad is not None else torch.zeros_like(p)
        for name, p in model.named_parameters()
    }


@pytest.mark.parametrize("granularity", GRANULARITIES)
@pytest.mark.parametrize("architecture", architectures())
def test_every_weight_on_a_nonzero_task_vector_gets_its_stages_gradient(
    architecture, granularity, target
):
    theta0 = initial_checkpoint(architecture, None, seed=0)
    members = stage_members(theta0, seed=1)
    batch = collate(target[0], np.arange(32))
    model = theta0.build_model()
    contexts = stage_contexts(theta0, members, target)
    assert [ctx.stage for ctx in contexts] == list(model.stages)
    # The stages split the parameters: every tensor is merged by exactly one stage.
    merged_names = [name for ctx in contexts for name in ctx.parameter_names]
    assert sorted(merged_names) == sorted(name for name, _ in model.named_parameters())
    for ctx in contexts:
        # A stage merges its own checkpoints only.
        assert {m.meta.component for m in ctx.members} == {ctx.stage}
        vectors = ctx.task_vectors(granularity)
        weights = torch.full((ctx.pool_size, len(vectors.groups)), 0.5, requires_grad=True)
        merged = vectors.merge(weights)
        loss = ctx.loss_with(merged, batch)
        (gradient,) = torch.autograd.grad(loss, weights)
        owner = owner_loss_gradients(theta0, ctx.full_state(merged), ctx.stage, batch)
        # The merge's objective is the owning stage's own loss, not another stage's.
        torch.testing.assert_close(
            loss.detach(), model_loss(theta0, ctx.full_state(merged), ctx.stage, batch)
        )
        for j, group in enumerate(vectors.groups):
            block = vectors.blocks[group]
            # Tensors the stage's loss depends on (an attention key bias, for one, it
            # provably does not: softmax ignores a shift shared by all keys).
            live = torch.cat([owner[name].reshape(-1) for name in block.names]).abs() > 1e-7
            for i in range(ctx.pool_size):
                if not bool((block.tau[i] != 0)[live].any()):
                    continue
                assert float(gradient[i, j].abs()) > 0, (
                    f"{architecture}/{granularity}: weight of member {ctx.labels[i]} on "
                    f"{ctx.stage} group '{group}' gets no gradient from the {ctx.stage} loss"
                )


def model_loss(theta0, state, stage, batch) -> torch.Tensor:
    model = theta0.build_model()
    model.load_state_dict(state)
    with torch.no_grad():
        return model.loss(batch, stage)
