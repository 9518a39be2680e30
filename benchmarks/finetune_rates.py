"""What each fine-tune rate does to an IMMP merge of a real pool, on target val and test.

Merges the pool for the target (IMMP, module level, the experiment budget without its
fine-tune), then fine-tunes the merge at each rate of `FINETUNE_LRS` from the same
start, as IMMP + Finetune does. Prints, per rate, the val ADE after every epoch until
it stops early as the experiment's would, the best one and the test ADE of the state
kept, beside the merge and constant velocity, which rate target val chooses, and its
val gain over the merge with the agent-clustered standard error (and the window-level
one, for comparison) that decides whether IMMP + Finetune keeps it (`significance`).
Each rate's run is also refit from the same start on train and val together, for the
epochs and at the rates val chose (`refit_on_train_and_val`), and its test ADE printed:
what the refit a kept fine-tune now gets changes on test.
Each rate's val gain is also split in time: over val's earlier and later windows (before
and from the median start step of their recording), each with its agent-clustered error.
A gain that holds only on the earlier half, nearer train in time, is the sign of a
recording that drifts toward test (README, "The fine-tune's acceptance").
Test ADE is printed to read, never used to choose.
Usage: python benchmarks/finetune_rates.py --target thor --arch gametheoretic --pool-dir DIR
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from immp_core.baselines.constant_velocity import constant_velocity_plan
from immp_core.data.domains import load_domain, sources_for
from immp_core.data.samples import SampleSet
from immp_core.evaluate import evaluate
from immp_core.experiment.budget import Budget
from immp_core.experiment.runner import merge_pool
from immp_core.merge import run_merge
from immp_core.merge.finetune import (
    FINETUNE_LRS,
    finetune,
    refit_on_train_and_val,
    refit_schedule,
)
from immp_core.merge.significance import agent_clusters, significant_gain
from immp_core.merge.validation import plan_errors


def later_windows(samples: SampleSet) -> np.ndarray:
    """(N,) True for a window starting at or after its recording's median start step."""
    later = np.zeros(len(samples), bool)
    for recording in np.unique(samples.recording):
        rows = samples.recording == recording
        steps = samples.start_step[rows]
        later[rows] = steps >= np.median(steps)
    return later


def halves_text(before: np.ndarray, after: np.ndarray, samples: SampleSet) -> str:
    """The val gain of `after` over `before` on val's earlier and later windows."""
    later = later_windows(samples)
    parts = []
    for name, rows in (("earlier", ~later), ("later", later)):
        indices = np.flatnonzero(rows)
        gain, error, _ = significant_gain(before[indices], after[indices], samples.subset(indices))
        spread = f"{gain / error:+.1f} SE" if error > 0 else "no spread"
        parts.append(f"{name} {rows.sum()} windows {gain:+.4f} m ({spread})")
    return "val gain by time: " + ", ".join(parts)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--target", required=True)
    parser.add_argument("--arch", required=True)
    parser.add_argument("--pool-dir", type=Path, required=True, help="an experiment's pool")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    budget = Budget()
    splits = load_domain(args.target)
    pool = merge_pool(args.pool_dir, sources_for(args.target), budget)
    params = {
        **budget.merge_params("immp", args.arch),
        "seed": args.seed,
        "finetune_epochs": 0,
    }
    merged = run_merge("immp", pool.theta0, pool.members, splits["train"], splits["val"], params)

    def merged_model() -> torch.nn.Module:
        model = pool.theta0.build_model()
        model.load_state_dict(merged.state)
        return model

    shown = ("val", "test")
    cv = {split: evaluate(constant_velocity_plan, splits[split])["ade"] for split in shown}
    start = {split: evaluate(merged_model(), splits[split])["ade"] for split in shown}
    errors = {"samples": splits["val"], "batch_size": 256, "max_neighbors": None, "device": "cpu"}
    start_errors = plan_errors(merged_model(), **errors)
    print(f"{args.target}/{args.arch}, seed {args.seed}: ADE val / test")
    print(f"  constant velocity  {cv['val']:.4f} / {cv['test']:.4f}")
    print(f"  IMMP (the start)   {start['val']:.4f} / {start['test']:.4f}")
    best: tuple[float, float, np.ndarray, float | None] | None = None
    for lr in FINETUNE_LRS:
        model = merged_model()
        history = finetune(
            model,
            splits["train"],
            splits["val"],
            epochs=budget.finetune_epochs,
            lr=lr,
            patience=budget.patience,
            batch_size=budget.batch_size,
            seed=args.seed,
        )
        kept = min(entry["val_ade"] for entry in history)
        test = evaluate(model, splits["test"])["ade"]
        curve = " ".join(f"{entry['val_ade']:.3f}" for entry in history)
        print(f"  fine-tune at {lr:g}: kept val {kept:.4f} / test {test:.4f}; val by epoch {curve}")
        tuned_errors = plan_errors(model, **errors)
        print(f"    {halves_text(start_errors, tuned_errors, splits['val'])}")
        schedule = refit_schedule(history)
        refit_test = None
        if schedule:
            refit = merged_model()
            refit_on_train_and_val(
                refit,
                splits["train"],
                splits["val"],
                schedule=schedule,
                batch_size=budget.batch_size,
                seed=args.seed,
            )
            refit_test = evaluate(refit, splits["test"])["ade"]
            epochs = f"{len(schedule)} epoch{'s' if len(schedule) > 1 else ''}"
            print(f"    refit on train + val, {epochs}: test {refit_test:.4f}")
        if best is None or kept < best[0]:
            best = (kept, lr, tuned_errors, refit_test)
    assert best is not None
    gain, error, significant = significant_gain(start_errors, best[2], splits["val"])
    window_level = (start_errors - best[2]).std(ddof=1) / np.sqrt(len(start_errors))
    agents = agent_clusters(splits["val"]).max() + 1
    print(
        f"target val chooses {best[1]:g}: val gain {gain:+.4f} m, agent-clustered standard "
        f"error {error:.4f} over {agents} agents (window-level {window_level:.4f} over "
        f"{len(start_errors)} windows); {'kept' if significant else 'not kept: the merge stays'}"
    )
    if significant and best[3] is not None:
        print(f"served (refit): test {best[3]:.4f}")


if __name__ == "__main__":
    main()
