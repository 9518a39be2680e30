"""`immp data list --json` and `immp data plot` on the shipped data (builds every domain once)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from immp_core.cli import main
from immp_core.data.domains import domain_names


def test_data_list_shows_every_domain_with_samples_in_every_split(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert main(["data", "list", "--json"]) == 0
    rows = {row["domain"]: row for row in json.loads(capsys.readouterr().out)}
    assert set(rows) == set(domain_names())
    for row in rows.values():
        assert all(row["splits"][split] > 0 for split in ("train", "val", "test")), row
    assert rows["zara2"]["sources"] == ["ethucy-wo-zara2", "thor", "crowdnav"]


def test_data_plot_writes_a_png(tmp_path: Path) -> None:
    out = tmp_path / "thor.png"
    assert main(["data", "plot", "thor", "--out", str(out), "--scenes", "3"]) == 0
    assert out.read_bytes()[:4] == b"\x89PNG"


def test_unknown_domain_is_a_one_line_error(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["data", "plot", "atlantis", "--out", "x.png"]) == 2
    assert "unknown domain 'atlantis'" in capsys.readouterr().err
