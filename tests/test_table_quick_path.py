"""The upload table's quick parser reads what the strict reader reads, and leaves it the rest.

`read_table` parses a well-formed table in one pass of numpy's C parser and hands any
other to the strict line-by-line reader. The quick path must give exactly the strict
reader's tracks where it answers, and answer nothing (so the strict reader names the
line) wherever the strict reader refuses the file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from immp_core.data.readers import read_thor
from immp_core.data.readers.table import _quick_tracks, _strict_tracks, read_table
from immp_core.data.tracks import Tracks
from immp_core.errors import DataFormatError

THOR_RUN = Path(__file__).resolve().parents[1] / "data" / "thor" / "thor1" / "exp-1-run-2.csv"
THOR_FPS = 100.0


def _thor_text() -> str:
    """A real recording (a shipped THÖR run) as an upload table, frame = time * 100."""
    tracks = read_thor(THOR_RUN)
    frames = np.round(tracks.t * THOR_FPS).astype(np.int64)
    rows = [
        f"{frame},{agent},{x:.4f},{y:.4f}"
        for frame, agent, x, y in zip(frames, tracks.agent_id, tracks.x, tracks.y, strict=True)
    ]
    return "frame,agent_id,x,y\n" + "\n".join(rows) + "\n"


def _roles_text(newline: str = "\n", space: str = "") -> str:
    """Columns out of order, a robot among humans, signs, exponents and blank lines."""
    lines = ["y,role,x,agent_id,frame"]
    for frame in range(25):
        for agent in (-7, 4, 2**53 + 1):
            role = "robot" if agent == 4 else "human"
            x = 0.1 * frame + agent % 7
            lines.append(f"{-0.2 * frame:.3e},{role},{space}{x},{agent},+{frame}")
        if frame == 10:
            lines.append("")
    return "\ufeff" + newline.join(lines) + newline


PLAIN_TABLES = {
    "thor-run": _thor_text(),
    "roles": _roles_text(),
    "roles-crlf-spaces": _roles_text("\r\n", " "),
}


def _assert_same_tracks(quick: Tracks, strict: Tracks) -> None:
    for column in ("agent_id", "t", "x", "y"):
        got, want = getattr(quick, column), getattr(strict, column)
        assert got.dtype == want.dtype
        np.testing.assert_array_equal(got, want)
    assert (quick.robot_ids, quick.source) == (strict.robot_ids, strict.source)


@pytest.mark.parametrize("name", PLAIN_TABLES)
def test_quick_path_reads_plain_tables_as_the_strict_reader(name: str) -> None:
    text = PLAIN_TABLES[name].removeprefix("\ufeff")
    quick = _quick_tracks(text, 2.5, "upload.csv")
    assert quick is not None  # these tables take the quick path
    _assert_same_tracks(quick, _strict_tracks(text, 2.5, "upload.csv"))
    _assert_same_tracks(read_table(PLAIN_TABLES[name].encode(), 2.5, "upload.csv"), quick)


def _with(row: int, field: int, value: str) -> str:
    lines = _roles_text().removeprefix("\ufeff").split("\n")
    fields = lines[row].split(",")
    fields[field] = value
    lines[row] = ",".join(fields)
    return "\n".join(lines)


# (case, table, the strict reader's message): the quick path must decline each.
LEFT_TO_STRICT = [
    # The C parser cuts text fields to 16 characters; the cut must never read as "robot".
    ("long-role", _with(5, 1, "robot" + "x" * 30), "unknown role 'robotxxxxxx"),
    ("spaced-role", _with(5, 1, " robot "), None),
    ("coordinate-far", _with(6, 2, "2e9"), "is beyond"),
    ("coordinate-nan", _with(6, 2, "nan"), "not a finite number: 'nan'"),
    ("text-agent-label", _with(7, 3, "ped_7"), None),
    ("empty-agent-label", _with(7, 3, ""), "empty value"),
    ("frame-nan", _with(7, 4, "nan"), "not a finite number: 'nan'"),
    ("frame-overflow", _with(7, 4, "1e999"), "not a finite number"),
    ("duplicate-row", _with(4, 4, "+0"), "duplicate row for agent"),
    ("role-change", _with(5, 1, "human"), "cannot change between robot and human"),
    ("quoted-header", '"frame",agent_id,x,y\n' + "\n".join(f"{i},1,0,0" for i in range(20)), None),
    ("too-few-rows", "frame,agent_id,x,y\n" + "\n".join(f"{i},1,0,0" for i in range(19)), "few"),
    ("blank-first-line", "\n" + _roles_text().removeprefix("\ufeff"), None),
    ("unknown-column", _roles_text().replace("role", "rol", 1), "unknown column"),
]


@pytest.mark.parametrize(
    ("case", "text", "message"), LEFT_TO_STRICT, ids=[case[0] for case in LEFT_TO_STRICT]
)
def test_quick_path_leaves_the_rest_to_the_strict_reader(
    case: str, text: str, message: str | None
) -> None:
    assert _quick_tracks(text, 2.5, "upload.csv") is None
    if message is None:  # the strict reader accepts it
        _assert_same_tracks(
            read_table(text.encode(), 2.5, "upload.csv"), _strict_tracks(text, 2.5, "upload.csv")
        )
        return
    with pytest.raises(DataFormatError) as caught:
        read_table(text.encode(), 2.5, "upload.csv")
    assert message in str(caught.value)
    assert caught.value.line is not None or case == "too-few-rows"
