"""IMMP: learn one merge weight per checkpoint and group against the target's own loss.

theta_g = theta_0,g + sum_i w[i, g] tau_i,g with w initialised to 1 / |P|, no clamp and
no global lambda (as the reference code); `init="best_member"` starts w instead on the
pool member best on target val (1 for it, 0 for the others). w trains with Adam on the
target train split using the loss of the stage being merged (stage by stage,
`merge/stages.py`: a GameTheoretic forecaster on its own loss, then the planner on
L_total; one stage for DIPP), evaluated by `torch.func.functional_call` on tensors
rebuilt every step with one matrix product per group. The learning rate halves on a
validation plateau (stepped once per epoch on the validation plan ADE, an earlier
stage's own validation loss, not per batch); training stops early when validation stops
improving, and the best-on-validation weights are kept (epoch 0, the start, included).
With `keep="last"` the weights train for every epoch at the constant rate and the last
are kept, as Alg. 1 is written: validation is recorded in the history but decides
nothing. Optionally the merged planner is then fine-tuned as an ordinary model (last
stage), and a kept fine-tune refit on target train and val together
(`merge/finetune.py`).
"""

from __future__ import annotations

import copy
from typing import Any

import torch

from immp_core.errors import InvalidParameterError
from immp_core.merge.context import MergeContext, MethodOutput
from immp_core.merge.finetune import (
    FINETUNE_LRS,
    PLATEAU_FACTOR,
    PLATEAU_PATIENCE,
    finetune_choosing_rate,
    finetune_units,
)
from immp_core.merge.registry import MAX_EPOCHS, MAX_LR, MergeMethod, MethodParameter, register
from immp_core.merge.task_vectors import GRANULARITIES, TaskVectors

KEEP_CHOICES = ("best", "last")
# Where the weights start: 1 / |P| each (the reference code), or all on the member that
# scores best on target val (each group's weight 1 for it, 0 for the others).
INIT_CHOICES = ("uniform", "best_member")
# The fine-tune's choices (FinetuneChoice.summary) sit in `selected` under this prefix.
FINETUNE_KEY_PREFIX = "finetune_"


class LearnedMerge(MergeMethod):
    name = "immp"
    summary = "learned merge weights per checkpoint and module group (IMMP), optional fine-tune"
    reference = "Interaction-Merged Motion Planning, ICCV 2025 (Alg. 1, merging step)"
    learned = True
    parameters = (
        MethodParameter(
            "granularity",
            "str",
            "module",
            "one weight per checkpoint and: model | module group | parameter tensor",
            choices=GRANULARITIES,
        ),
        MethodParameter(
            "epochs", "int", 20, "merge-weight training epochs", minimum=0, maximum=MAX_EPOCHS
        ),
        MethodParameter(
            "init",
            "str",
            "uniform",
            "where the weights start: uniform = 1/|P| each (the reference code); best_member "
            "= all on the pool member best on target val, so with keep=best the merge is "
            "never worse on val than that member",
            choices=INIT_CHOICES,
        ),
        MethodParameter(
            "lr",
            "float",
            None,
            "Adam learning rate of the weights (default: the backbone's paper rate, merge_lr)",
            minimum=0.0,
            maximum=MAX_LR,
            optional=True,
        ),
        MethodParameter(
            "keep",
            "str",
            "best",
            "which weights to keep: best = the epoch best on target val (early stopping, the "
            "rate halved on val plateaus); last = the weights after every epoch at the constant "
            "rate (Alg. 1 as written; val is recorded, never decides)",
            choices=KEEP_CHOICES,
        ),
        MethodParameter(
            "patience",
            "int",
            5,
            "epochs without a better validation plan ADE before stopping (keep=best)",
            minimum=1,
            maximum=MAX_EPOCHS,
        ),
        MethodParameter(
            "finetune_epochs",
            "int",
            0,
            "ordinary fine-tuning epochs after merging",
            minimum=0,
            maximum=MAX_EPOCHS,
        ),
        MethodParameter(
            "finetune_lr",
            "float",
            None,
            "Adam learning rate of fine-tuning (default: each of 1e-3, 3e-4, 1e-4 from the "
            "merged start, the best on target val kept)",
            minimum=0.0,
            maximum=MAX_LR,
            optional=True,
        ),
        MethodParameter(
            "finetune_refit",
            "bool",
            True,
            "refit a kept fine-tune on target train and val together, at the rate and for "
            "the epochs val chose (false: serve the fine-tuned state val chose)",
        ),
        MethodParameter(
            "finetune_blend",
            "float",
            1.0,
            "share of the fine-tune's change judged on val and served: 1 serves the fine-tune, "
            "0.5 the midpoint of the merge and the fine-tune in weight space (WiSE-FT)",
            minimum=0.0,
            maximum=1.0,
        ),
    )

    def run(self, context: MergeContext, params: dict[str, Any]) -> MethodOutput:
        finetune_epochs = params["finetune_epochs"] if context.is_last_stage else 0
        if len(context.train) == 0 and params["epochs"] + finetune_epochs > 0:
            raise InvalidParameterError("the target train split has no samples to learn from")
        vectors = context.task_vectors(params["granularity"])
        weights, start_member, best_score = _initial_weights(context, vectors, params["init"])
        lr = params["lr"] if params["lr"] is not None else context.model.merge_lr
        optimizer = torch.optim.Adam([weights], lr=lr)
        scheduler = torch.optim.lr_scheduler.ReduceLROnPlateau(
            optimizer, factor=PLATEAU_FACTOR, patience=PLATEAU_PATIENCE
        )
        steps = context.steps_per_epoch()
        rates = 1 if params["finetune_lr"] is not None else len(FINETUNE_LRS)
        finetuning = finetune_units(
            len(context.train),
            len(context.val),
            epochs=finetune_epochs,
            rates=rates,
            batch_size=context.batch_size,
        )
        context.progress.plan(params["epochs"] * steps + finetuning)

        criterion = context.criterion
        best_weights, best_epoch, stale = weights.detach().clone(), 0, 0
        history: list[dict[str, Any]] = [
            {
                "phase": "merge",
                "epoch": 0,
                "train_loss": None,
                criterion: best_score,
                "lr": lr,
            }
        ]
        for epoch in range(1, params["epochs"] + 1):
            context.model.train()
            total = torch.zeros((), device=context.device)
            count = 0
            for batch in context.train_batches(epoch):
                context.progress.check()
                optimizer.zero_grad(set_to_none=True)
                loss = context.loss_with(vectors.merge(weights), batch)
                loss.backward()
                optimizer.step()
                total += loss.detach() * len(batch)
                count += len(batch)
                context.progress.advance(loss.detach())
            current = context.val_score(vectors.merge(weights.detach()))
            if params["keep"] == "best":
                scheduler.step(current)
            history.append(
                {
                    "phase": "merge",
                    "epoch": epoch,
                    "train_loss": float(total) / max(count, 1),
                    criterion: current,
                    "lr": optimizer.param_groups[0]["lr"],
                }
            )
            if params["keep"] == "last" or current < best_score:
                best_score, best_weights, best_epoch, stale = (
                    current,
                    weights.detach().clone(),
                    epoch,
                    0,
                )
            else:
                stale += 1
                if stale >= params["patience"]:
                    break
        # Early stopping skips the rest of the merge epochs; fine-tuning starts after them.
        context.progress.skip_to(params["epochs"] * steps)

        parameters = vectors.merge(best_weights)
        selected: dict[str, Any] = {"best_epoch": best_epoch, criterion: best_score}
        if start_member is not None:
            selected["start_member"] = context.labels[start_member]
        before_finetune = None
        if finetune_epochs > 0:
            before_finetune = parameters
            model = copy.deepcopy(context.model)
            model.load_state_dict(context.full_state(parameters))
            choice = finetune_choosing_rate(
                model,
                context.train,
                context.val,
                epochs=finetune_epochs,
                lr=params["finetune_lr"],
                patience=params["patience"],
                refit=params["finetune_refit"],
                blend=params["finetune_blend"],
                batch_size=context.batch_size,
                max_neighbors=context.max_neighbors,
                seed=context.seed,
                device=context.device,
                progress=context.progress,
            )
            history.extend(choice.history)
            parameters = {name: p.detach() for name, p in model.named_parameters()}
            selected.update(
                {FINETUNE_KEY_PREFIX + key: value for key, value in choice.summary().items()}
            )
        report = {
            label: {group: float(best_weights[i, j]) for j, group in enumerate(vectors.groups)}
            for i, label in enumerate(context.labels)
        }
        return MethodOutput(parameters, report, history, selected, before_finetune)


register(LearnedMerge())


def _initial_weights(
    context: MergeContext, vectors: TaskVectors, init: str
) -> tuple[torch.Tensor, int | None, float]:
    """The (P, G) weights training starts from, the member they sit on (best_member only)
    and their val score (for best_member, the one that chose the member)."""
    pool_size, groups = context.pool_size, len(vectors.groups)
    if init == "uniform":
        start = torch.full((pool_size, groups), 1.0 / pool_size, device=context.device)
        return start.requires_grad_(), None, context.val_score(vectors.merge(start))
    scores = []
    for member in range(pool_size):
        one_hot = torch.zeros((pool_size, groups), device=context.device)
        one_hot[member] = 1.0
        scores.append(context.val_score(vectors.merge(one_hot)))
    # The first of equal scores: the pool's order decides a tie, never chance.
    best = min(range(pool_size), key=scores.__getitem__)
    start = torch.zeros((pool_size, groups), device=context.device)
    start[best] = 1.0
    return start.requires_grad_(), best, scores[best]
