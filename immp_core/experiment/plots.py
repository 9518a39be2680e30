"""Pictures of an experiment: learned merge weights (source x module) and sample plans."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from immp_core.data.plots import plot_scenes
from immp_core.data.samples import SampleSet
from immp_core.experiment.comparison import BAR_PERCENT, REFERENCE, Setting
from immp_core.experiment.ranking import rho_text
from immp_core.merge.stages import weight_tables


def plot_weight_heatmap(
    weights: dict[str, dict[str, float]], out: Path, title: str, last_stage: str = "planner"
) -> None:
    """Per merged stage (one row of panels each, e.g. forecaster then planner): every
    checkpoint x group, and the sum per source domain x group."""
    tables = weight_tables(weights, last_stage)
    heights = [max(2.5, 0.28 * len(table) + 1.2) for table in tables.values()]
    fig, axes = plt.subplots(
        len(tables),
        2,
        figsize=(12, sum(heights) + 0.5),
        gridspec_kw={"width_ratios": [1, 1], "height_ratios": heights},
        squeeze=False,
    )
    for row_axes, (stage, table) in zip(axes, tables.items(), strict=True):
        members = list(table)
        groups = list(next(iter(table.values())))
        grid = np.array([[table[m][g] for g in groups] for m in members])
        per_source: dict[str, np.ndarray] = {}
        for member, values in zip(members, grid, strict=True):
            source = member.split(":")[0].split("/")[0]
            per_source[source] = per_source.get(source, np.zeros(len(groups))) + values
        sources = list(per_source)
        summed = np.array([per_source[s] for s in sources])
        for ax, data, labels, name in (
            (row_axes[0], grid, members, "per checkpoint"),
            (row_axes[1], summed, sources, "summed per source"),
        ):
            bound = float(np.abs(data).max()) or 1.0
            image = ax.imshow(data, cmap="RdBu_r", vmin=-bound, vmax=bound, aspect="auto")
            ax.set_xticks(range(len(groups)), groups)
            ax.set_yticks(range(len(labels)), labels, fontsize=7 if len(labels) > 12 else 9)
            ax.set_title(f"{stage} merge weight w, {name}")
            for (i, j), value in np.ndenumerate(data):
                if data.shape[0] <= 16:
                    ax.text(j, i, f"{value:.2f}", ha="center", va="center", fontsize=7)
            fig.colorbar(image, ax=ax, shrink=0.8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def plot_source_ranking(ranking: dict[str, Any], out: Path, title: str) -> None:
    """The paper's Fig. 3: summed merge weight per source and the weight per member beside
    its zero-shot val ADE, sources ordered best zero-shot first; `ranking` is one
    `source_ranking` answer (one made before the weight per member has two panels)."""
    val_ade = ranking["val_ade"]
    sources = sorted(val_ade, key=val_ade.__getitem__)
    per_member = ranking.get("weight_per_member")
    panels = 3 if per_member else 2
    fig, axes = plt.subplots(
        1, panels, figsize=(5.5 * panels, 0.45 * len(sources) + 2.2), sharey=True
    )
    positions = np.arange(len(sources))
    axes[0].barh(positions, [ranking["total_weight"][s] for s in sources], color="tab:blue")
    axes[0].set_yticks(positions, sources)
    axes[0].invert_yaxis()
    axes[0].set_xlabel("learned merge weight, summed per source")
    if per_member:
        axes[1].barh(positions, [per_member[s] for s in sources], color="tab:cyan")
        axes[1].set_xlabel("weight per member (each stage's mean, added)")
    axes[-1].barh(positions, [val_ade[s] for s in sources], color="tab:orange")
    axes[-1].set_xlabel("zero-shot ADE on the target val split (m)")
    rho = rho_text(ranking["spearman"])
    title_text = f"{title}: Spearman rho (higher weight vs lower ADE) = {rho}"
    if per_member:
        title_text += f", per member {rho_text(ranking.get('spearman_per_member'))}"
    fig.suptitle(title_text)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def plot_source_ablation(payload: dict[str, Any], out: Path, title: str) -> None:
    """A source's worth to the merge (val ADE lost without it) beside its summed weight in
    the full merge and its zero-shot val ADE, most worth first; `payload`: a
    `source_ablation` answer."""
    worth = payload["worth"]["val"]
    sources = sorted(worth, key=worth.__getitem__, reverse=True)
    zero_shot = payload["zero_shot_val_ade"]
    fig, axes = plt.subplots(1, 3, figsize=(16.5, 0.45 * len(sources) + 2.2), sharey=True)
    positions = np.arange(len(sources))
    axes[0].barh(positions, [worth[s] for s in sources], color="tab:green")
    axes[0].axvline(0.0, color="black", linewidth=0.8)
    axes[0].set_yticks(positions, sources)
    axes[0].invert_yaxis()
    axes[0].set_xlabel("val ADE lost by the merge without it (m)")
    axes[1].barh(positions, [payload["total_weight"].get(s, 0.0) for s in sources])
    axes[1].set_xlabel("learned merge weight, summed per source")
    axes[2].barh(positions, [zero_shot.get(s, np.nan) for s in sources], color="tab:orange")
    axes[2].set_xlabel("zero-shot ADE on the target val split (m)")
    fig.suptitle(
        f"{title}: Spearman rho against worth: summed weight "
        f"{rho_text(payload['weight_vs_worth'])}, per member "
        f"{rho_text(payload['weight_per_member_vs_worth'])}, zero-shot "
        f"{rho_text(payload['zero_shot_vs_worth'])}"
    )
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def plot_immp_ranking(rankings: list[dict[str, Any]], out: Path, title: str) -> bool:
    """`plot_source_ranking` of the first module-level IMMP run (its seed in the title);
    False where there is none."""
    immp = [r for r in rankings if r["method"] == "immp" and r["val_ade"]]
    if immp:
        plot_source_ranking(immp[0], out, f"{title} (seed {immp[0]['seed']})")
    return bool(immp)


def plot_against_constant_velocity(settings: list[Setting], out: Path) -> None:
    """Each method's test ADE change against constant velocity (%), one panel per setting,
    the seeds' spread as error bars and the bar as a dashed line."""
    fig, axes = plt.subplots(
        1, len(settings), figsize=(4.2 * len(settings) + 1.5, 5.2), sharey=True, squeeze=False
    )
    labels = list(dict.fromkeys(r["label"] for s in settings for r in s.payload["summary"]))
    positions = np.arange(len(labels))
    for axis, setting in zip(axes[0], settings, strict=True):
        rows = {row["label"]: row for row in setting.payload["summary"]}
        reference = setting.rows[REFERENCE]["ade"]
        changes = [
            setting.change(rows[label]["method"], "ade") if label in rows else np.nan
            for label in labels
        ]
        spread = [
            100 * rows[label]["ade_std"] / reference if label in rows else 0 for label in labels
        ]
        colours = ["tab:green" if c <= -BAR_PERCENT else "tab:gray" for c in changes]
        axis.barh(positions, changes, xerr=spread, color=colours, capsize=2)
        axis.axvline(-BAR_PERCENT, color="tab:red", linestyle="--", linewidth=1)
        axis.axvline(0, color="black", linewidth=0.8)
        axis.set_title(f"{setting.name}\n({setting.seeds_text()})", fontsize=9)
        axis.set_xlabel("test ADE vs constant velocity (%)")
    axes[0][0].set_yticks(positions, labels)
    axes[0][0].invert_yaxis()
    fig.suptitle(f"Table 1: change against constant velocity (dashed: -{BAR_PERCENT:.0f} %)")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def plot_sample_plans(test: SampleSet, plans: dict[str, np.ndarray], out: Path, title: str) -> None:
    plot_scenes(test, out, title=title, count=6, seed=0, plans=plans)


def plot_merge_curve(payload: dict[str, Any], out: Path, title: str) -> None:
    """`merge_curve.curve_payload`: per split, the merge's plan ADE against its epochs, the
    change's agent-clustered standard error as error bars, constant velocity dashed."""
    points = payload["points"]
    splits = list(points[0]["scores"])
    fig, axes = plt.subplots(1, len(splits), figsize=(4.2 * len(splits), 3.8), squeeze=False)
    epochs = [point["epochs"] for point in points]
    for axis, split in zip(axes[0], splits, strict=True):
        scores = [point["scores"][split] for point in points]
        axis.errorbar(
            epochs,
            [s["ade"] for s in scores],
            yerr=[s["change_standard_error"] for s in scores],
            marker="o",
            capsize=3,
            label="IMMP merge (keep=last)",
        )
        axis.axhline(
            payload["constant_velocity_ade"][split],
            color="tab:red",
            linestyle="--",
            linewidth=1,
            label="constant velocity",
        )
        axis.set_title(f"target {split}")
        axis.set_xlabel("merge-weight epochs (0: the start)")
        axis.set_ylabel("plan ADE (m)")
    axes[0][0].legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
