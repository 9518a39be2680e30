"""How well a DTPP checkpoint's learned cost picks among its leaves, on a real split.

Prints the plan ADE of the plan (the leaves' expectation under softmax(-cost)), of the
cheapest leaf (DTPP's own choice), of the best of its leaves for each sample (the oracle:
what a perfect scorer would reach), and of constant velocity on the same windows, each
also as a ratio to constant velocity. A cheapest leaf far above the oracle means the
leaves hold good plans that the scorer does not pick. Also printed: how often each leaf
is the cheapest (leaf 0 is keep-keep, constant velocity plus its learned corrections); a
cost that always picks one leaf makes the tree a single residual planner.
Usage: python benchmarks/dtpp_scorer.py CHECKPOINT --domain zara2 [--split val]
"""

from __future__ import annotations

import argparse

import torch

from immp_core.baselines.constant_velocity import constant_velocity_plan
from immp_core.checkpoints import load_checkpoint
from immp_core.data.batch import iterate_batches
from immp_core.data.domains import load_split
from immp_core.models.dtpp import Dtpp


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", help="a DTPP checkpoint file (.safetensors)")
    parser.add_argument("--domain", required=True)
    parser.add_argument("--split", default="val", choices=("train", "val", "test"))
    args = parser.parse_args()
    model = load_checkpoint(args.checkpoint).build_model().eval()
    if not isinstance(model, Dtpp):
        parser.error(f"checkpoint: {args.checkpoint} is not a DTPP planner")
    errors: dict[str, list[torch.Tensor]] = {
        "plan (expectation)": [],
        "cheapest leaf": [],
        "oracle leaf": [],
        "constant velocity": [],
    }
    cheapest: list[torch.Tensor] = []
    with torch.no_grad():
        for batch in iterate_batches(load_split(args.domain, args.split), 256):
            tree = model.grow(batch)
            truth = batch.ego_future

            def ade(plan: torch.Tensor, truth: torch.Tensor = truth) -> torch.Tensor:
                return (plan - truth).norm(dim=-1).mean(-1)

            errors["plan (expectation)"].append(ade(tree.plan))
            errors["cheapest leaf"].append(ade(tree.cheapest))
            cheapest.append(tree.cost.argmin(dim=-1))
            errors["oracle leaf"].append(ade(tree.leaves, truth.unsqueeze(1)).min(-1).values)
            errors["constant velocity"].append(ade(constant_velocity_plan(batch)))
    means = {name: float(torch.cat(parts).mean()) for name, parts in errors.items()}
    reference = means["constant velocity"]
    print(f"{args.checkpoint} on {args.domain} {args.split}:")
    for name, value in means.items():
        print(f"  {name:<26} ADE {value:.4f}  ({value / reference:.3f}x constant velocity)")
    picks = torch.cat(cheapest)
    leaves, counts = picks.unique(return_counts=True)
    shares = ", ".join(
        f"leaf {leaf}: {count / len(picks):.1%}"
        for leaf, count in sorted(
            zip(leaves.tolist(), counts.tolist(), strict=True), key=lambda pair: -pair[1]
        )
    )
    print(f"  cheapest leaf over {len(picks)} windows: {shares}")


if __name__ == "__main__":
    main()
