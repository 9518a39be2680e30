"""The Fig. 3 reference's own reliability: the agent bootstrap, and `immp
reference-reliability` on a tiny real pool."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from immp_core.cli import main
from immp_core.data.domains import load_split
from immp_core.evaluate import evaluate
from immp_core.experiment.reference_reliability import replica_agreement
from immp_core.pool import load_pool

SOURCES = ("eth", "hotel", "zara1")


def _two_agent_errors(windows: int) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Three sources over two agents of `windows` windows each, every window of an agent
    alike: agent 0 ranks a < b < c, agent 1 c < b < a, and both together a < c < b."""
    per_agent = {"a": (0.0, 2.2), "b": (1.0, 1.5), "c": (2.0, 0.4)}
    clusters = np.repeat([0, 1], windows)
    errors = {s: np.repeat(np.array(levels), windows) for s, levels in per_agent.items()}
    return errors, clusters


def test_replicas_draw_whole_agents() -> None:
    errors, clusters = _two_agent_errors(100)
    rhos = replica_agreement(errors, clusters, draws=400, seed=0)
    # A replica holds agent 0 twice (rho 0.5 to the split's own a < c < b), agent 1 twice
    # (-0.5) or both (1.0): about half the replicas reach the bar. Windows drawn one by
    # one would keep both agents' shares near half and agree nearly always.
    assert set(np.round(rhos, 6)) == {0.5, -0.5, 1.0}
    assert 0.35 < float((rhos >= 0.7).mean()) < 0.65
    assert np.isclose(rhos, -0.5).mean() == pytest.approx(0.25, abs=0.08)


def test_replicas_of_well_separated_sources_agree_with_the_split() -> None:
    generator = np.random.default_rng(1)
    clusters = np.repeat(np.arange(20), 10)
    errors = {
        name: level + 0.01 * generator.standard_normal(len(clusters))
        for name, level in (("a", 0.5), ("b", 0.7), ("c", 0.9), ("d", 1.1))
    }
    rhos = replica_agreement(errors, clusters, draws=200, seed=0)
    assert np.all(rhos == 1.0)


def test_reliability_of_a_tiny_pool(
    tmp_path: Path,
    tiny_premerge: Callable[[str, Path, int], None],
    capsys: pytest.CaptureFixture[str],
) -> None:
    pool_dir = tmp_path / "pool"
    for source in SOURCES:
        tiny_premerge(source, pool_dir, 1)
    args = ["reference-reliability", "--target", "thor", "--pool-dir", str(pool_dir)]
    assert main([*args, "--draws", "50"]) == 0
    first = json.loads((pool_dir / "reliability.json").read_text())
    # Two other builds: one scored the sources as this one did, one in the reverse order.
    builds = {}
    for name, sign in (("same", 1.0), ("reversed", -1.0)):
        builds[name] = tmp_path / name
        builds[name].mkdir()
        scores = {source: sign * ade for source, ade in first["val_ade"].items()}
        payload = {"target": "thor", "source_val_ade": scores}
        (builds[name] / "results.json").write_text(json.dumps(payload))
    recorded = [arg for path in builds.values() for arg in ("--recorded", str(path))]
    assert main([*args, *recorded, "--draws", "50"]) == 0
    written = json.loads((pool_dir / "reliability.json").read_text())
    assert written["other_builds_spearman"] == {
        str(builds["same"]): pytest.approx(1.0),
        str(builds["reversed"]): pytest.approx(-1.0),
    }

    best = load_pool(pool_dir, selections=["best_ade"]).last_stage_members()
    splits = {split: load_split("thor", split) for split in ("val", "test")}
    for split in ("val", "test"):
        expected = {m.meta.domain: evaluate(m.build_model(), splits[split])["ade"] for m in best}
        # The per-window errors average to the zero-shot scores `immp ranking` reads.
        assert written[f"{split}_ade"] == pytest.approx(expected, rel=1e-6)
    assert written["replicas"]["draws"] == 50
    assert written["val_agents"] == len(
        {(r, e) for r, e in zip(splits["val"].recording, splits["val"].ego_id, strict=True)}
    )
    assert "Spearman val vs test ranking" in capsys.readouterr().out


def test_a_pool_holding_the_target_is_refused(
    tmp_path: Path,
    tiny_premerge: Callable[[str, Path, int], None],
    capsys: pytest.CaptureFixture[str],
) -> None:
    pool_dir = tmp_path / "pool"
    for source in ("ethucy-wo-hotel", "hotel"):
        tiny_premerge(source, pool_dir, 1)
    assert main(["reference-reliability", "--target", "eth", "--pool-dir", str(pool_dir)]) == 2
    assert "holds ethucy-wo-hotel, which shares recordings with 'eth'" in capsys.readouterr().err
    assert not (pool_dir / "reliability.json").exists()
