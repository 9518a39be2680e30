"""CrowdNav: the committed file is what its command makes, and reads back as sane episodes."""

from __future__ import annotations

import gzip
import hashlib
import importlib.util
import re
from pathlib import Path

import numpy as np
import pytest

from immp_core import STEP_SECONDS
from immp_core.data import crowdnav
from immp_core.data.crowdnav import read_crowdnav
from immp_core.data.tracks import Tracks
from immp_core.errors import DataFormatError

DATA_DIR = Path(__file__).resolve().parents[1] / "data" / "crowdnav"
COMMITTED = DATA_DIR / "episodes.csv.gz"
README = (DATA_DIR / "README.md").read_text()
SEED = int(re.search(r"--seed (\d+)", README).group(1))  # type: ignore[union-attr]
EPISODES = int(re.search(r"--episodes (\d+)", README).group(1))  # type: ignore[union-attr]

needs_pyrvo = pytest.mark.skipif(
    importlib.util.find_spec("pyrvo") is None,
    reason="pyrvo (optional extra 'sim': pip install -e '.[sim]') is not installed",
)


@pytest.fixture(scope="module")
def episodes() -> list[Tracks]:
    return read_crowdnav(COMMITTED)


def test_readme_states_the_committed_files_sha256() -> None:
    digest = hashlib.sha256(COMMITTED.read_bytes()).hexdigest()
    assert f"`{digest}`" in README


@needs_pyrvo
def test_first_episodes_regenerate_byte_for_byte() -> None:
    committed = gzip.decompress(COMMITTED.read_bytes()).decode("ascii")
    regenerated = ",".join(crowdnav.COLUMNS) + "\n"
    for index in range(3):
        regenerated += "".join(crowdnav.episode_lines(crowdnav.simulate_episode(SEED, index)))
    assert committed[: len(regenerated)] == regenerated
    assert committed[len(regenerated) :].startswith("3,0,0,")


@needs_pyrvo
def test_writing_is_deterministic_and_gzip_carries_no_timestamp(tmp_path: Path) -> None:
    first, second = tmp_path / "a.csv.gz", tmp_path / "b.csv.gz"
    crowdnav.write_crowdnav(first, 2, seed=7, progress=False)
    crowdnav.write_crowdnav(second, 2, seed=7, progress=False)
    assert first.read_bytes() == second.read_bytes()
    assert first.read_bytes()[4:8] == b"\x00\x00\x00\x00"
    other = tmp_path / "c.csv.gz"
    crowdnav.write_crowdnav(other, 2, seed=8, progress=False)
    assert gzip.decompress(other.read_bytes()) != gzip.decompress(first.read_bytes())


def test_reader_gives_one_sane_episode_per_id(episodes: list[Tracks]) -> None:
    assert len(episodes) == EPISODES
    for tracks in episodes:
        (robot,) = tracks.robot_ids
        assert robot == crowdnav.ROBOT_ID
        times = np.unique(tracks.t)
        assert len(times) >= crowdnav.MIN_FRAMES
        np.testing.assert_allclose(np.diff(times), STEP_SECONDS, atol=1e-9)
        assert len(tracks.agents) == 1 + crowdnav.NUM_HUMANS
        # Every agent is present at every frame, robot included.
        assert len(tracks) == len(times) * len(tracks.agents)


def test_robot_crosses_and_humans_move(episodes: list[Tracks]) -> None:
    for tracks in episodes[:200]:
        order = np.lexsort((tracks.t, tracks.agent_id))
        xy = np.stack([tracks.x[order], tracks.y[order]], axis=1)
        frames = len(np.unique(tracks.t))
        paths = xy.reshape(len(tracks.agents), frames, 2)  # agent 0 = robot first
        np.testing.assert_allclose(paths[0, 0], [0.0, -4.0], atol=1e-3)
        assert np.linalg.norm(paths[0, -1] - [0.0, 4.0]) < crowdnav.ROBOT_RADIUS
        travelled = np.linalg.norm(paths[1:, -1] - paths[1:, 0], axis=1)
        assert travelled.mean() > 3.0
        clearance = np.linalg.norm(paths[1:] - paths[0], axis=2).min()
        # No contact (the redraw rule), up to the 3-decimal rounding of the file.
        assert clearance > crowdnav.ROBOT_RADIUS + crowdnav.HUMAN_RADIUS - 2e-3


GOOD = "episode,frame,agent_id,x,y,role\n0,0,0,0.0,-4.0,robot\n0,0,1,1.0,2.0,human\n"


@pytest.mark.parametrize(
    ("text", "line", "field"),
    [
        ("episode,frame,agent,x,y,role\n0,0,0,0,0,robot\n", 1, None),
        (GOOD + "0,1,0,abc,-3.9,robot\n", 4, "x"),
        (GOOD + "0,1,0,0.1,nan,robot\n", 4, "y"),
        (GOOD + "0,1.5,0,0.1,0.2,robot\n", 4, "frame"),
        (GOOD + "0,1,0,0.1,0.2,cyclist\n", 4, "role"),
        (GOOD + "0,0,1,1.0,2.0,human\n", 4, "agent_id"),
        (GOOD + "0,1,0,0.1\n", 4, None),
        (GOOD + "0,1,1,1.0,2.0,robot\n", 4, "role"),
        (GOOD + "1,0,3,1.0,2.0,human\n", None, "role"),
    ],
    ids=[
        "header",
        "non-number",
        "nan",
        "frame-not-int",
        "unknown-role",
        "duplicate",
        "short-row",
        "role-changes",
        "episode-without-robot",
    ],
)
def test_malformed_files_name_line_and_field(
    tmp_path: Path, text: str, line: int | None, field: str | None
) -> None:
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(DataFormatError) as raised:
        read_crowdnav(path)
    assert raised.value.file == str(path)
    assert raised.value.line == line
    assert raised.value.field == field


def test_plain_csv_reads_like_gzip(tmp_path: Path) -> None:
    plain = tmp_path / "ok.csv"
    plain.write_text(GOOD)
    packed = tmp_path / "ok.csv.gz"
    packed.write_bytes(gzip.compress(GOOD.encode(), mtime=0))
    for path in (plain, packed):
        (tracks,) = read_crowdnav(path)
        assert tracks.robot_ids == frozenset({0})
        np.testing.assert_allclose(tracks.x, [0.0, 1.0])
