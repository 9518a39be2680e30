"""Pictures of samples: ego past, ego future and neighbours in the ego frame."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from immp_core.data.samples import SampleSet


def plot_scenes(
    samples: SampleSet,
    out: Path,
    *,
    title: str,
    count: int = 6,
    seed: int = 0,
    plans: dict[str, np.ndarray] | None = None,
) -> None:
    """A grid of `count` random samples; `plans` adds named (N, 12, 2) plans per sample."""
    if len(samples) == 0:
        raise ValueError("no samples to plot")
    chosen = np.random.default_rng(seed).choice(
        len(samples), min(count, len(samples)), replace=False
    )
    cols = min(3, len(chosen))
    rows = int(np.ceil(len(chosen) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 4.2 * rows), squeeze=False)
    for ax, index in zip(axes.flat, chosen, strict=False):
        lo, hi = samples.neighbor_offsets[index], samples.neighbor_offsets[index + 1]
        for row in range(lo, hi):
            past = samples.neighbor_past[row][samples.neighbor_past_mask[row]]
            future = samples.neighbor_future[row][samples.neighbor_future_mask[row]]
            ax.plot(past[:, 0], past[:, 1], color="0.55", lw=1)
            ax.plot(future[:, 0], future[:, 1], color="0.8", lw=1, ls=":")
            if len(past):
                ax.plot(*past[-1], "o", color="0.55", ms=3)
        ego = samples.ego_past[index][samples.ego_past_mask[index]]
        ax.plot(ego[:, 0], ego[:, 1], "-o", color="tab:blue", ms=3, label="ego past")
        ax.plot(*samples.ego_future[index].T, "-", color="tab:green", lw=2, label="ego future")
        for name, plan in (plans or {}).items():
            ax.plot(*plan[index].T, "--", lw=1.5, label=name)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(f"sample {index}: {hi - lo} neighbours", fontsize=9)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(chosen) :]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=7, loc="best")
    fig.suptitle(f"{title}: ego frame, metres (grey: neighbours, dotted: their future)")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
