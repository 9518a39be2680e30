"""The generic upload table: CSV with a header row `frame,agent_id,x,y[,role]`.

Columns may come in any order. Any other column is rejected rather than ignored, so a
misspelt `role` cannot silently turn every agent into a human. Header names are exact
(lower case). `role` is `robot` or `human`; without the column every agent is human.
`frame` is any clock reading, t = frame / fps: frame numbers (`12`, `12.0`) at the
recording's frame rate, or timestamps on an irregular clock (seconds with fps 1,
milliseconds with fps 1000); `to_grid` resamples either. `agent_id` is any label: integers
are compared as numbers, any other labels (`ped_7`) as text. Coordinates are metres within
+-MAX_COORDINATE.

A well-formed table (the common large upload) is parsed in one pass of numpy's C
parser; any other goes through the strict line-by-line reader, which reads it the same
way or names the line and column of its first problem.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from immp_core import MAX_COORDINATE
from immp_core.data.readers.parsing import (
    MIN_ROWS,
    Kind,
    Rows,
    collection_paused,
    csv_fields,
    first_repeat,
    first_role_change,
    load_text,
    quick_csv_columns,
)
from immp_core.data.speeds import check_plausible_speed
from immp_core.data.tracks import Tracks
from immp_core.errors import DataFormatError

REQUIRED_COLUMNS = ("frame", "agent_id", "x", "y")
ROLE_COLUMN = "role"
ROLES = ("robot", "human")
NUMERIC_COLUMNS: dict[str, Kind] = {
    "frame": "float",
    "agent_id": "label",
    "x": "float",
    "y": "float",
}


def read_table(source: str | Path | bytes, fps: float, name: str) -> Tracks:
    """An uploaded table as tracks; `source` is a path or the file's bytes, `name` its name."""
    fps = _check_fps(fps, name)
    text = load_text(source, name)
    quick = _quick_tracks(text, fps, name)
    tracks = quick if quick is not None else _strict_tracks(text, fps, name)
    check_plausible_speed(tracks, name)
    return tracks


def _strict_tracks(text: str, fps: float, name: str) -> Tracks:
    """The table read line by line: any problem raises with its line and column."""
    with collection_paused():
        numbered = csv_fields(text, name)
        if not numbered:
            raise DataFormatError("empty file", file=name)
        header_line, header = numbered[0]
        columns = _check_header(header, header_line, name)
        rows = Rows.build(numbered[1:], columns, name)
        del numbered
        values = rows.convert(NUMERIC_COLUMNS)
    for column in ("x", "y"):
        far = np.abs(values[column]) > MAX_COORDINATE
        if far.any():
            row = int(np.argmax(far))
            raise rows.error(
                row, column, f"coordinate {values[column][row]!r} is beyond +-{MAX_COORDINATE:g} m"
            )
    rows.check_unique("frame", values["frame"], "agent_id", values["agent_id"])
    robot_ids: frozenset[int] = frozenset()
    if ROLE_COLUMN in columns:
        roles = rows.text(ROLE_COLUMN)
        unknown = ~np.isin(roles, ROLES)
        if unknown.any():
            row = int(np.argmax(unknown))
            raise rows.error(
                row, ROLE_COLUMN, f"unknown role {str(roles[row])!r} (expected 'robot' or 'human')"
            )
        robot_ids = rows.robot_ids("agent_id", values["agent_id"], roles == "robot", ROLE_COLUMN)
    rows.check_enough()
    return Tracks(
        values["agent_id"], values["frame"] / fps, values["x"], values["y"], robot_ids, name
    )


def _quick_tracks(text: str, fps: float, name: str) -> Tracks | None:
    """The tracks of a table with nothing to explain, parsed without Python objects per row.

    None whenever `_strict_tracks` could refuse the file or read it differently; it
    then reads the file, accepting it or naming the problem's line.
    """
    first_line = text.split("\n", 1)[0].removesuffix("\r")
    header = [column.strip() for column in first_line.split(",")]
    allowed = {*REQUIRED_COLUMNS, ROLE_COLUMN}
    if len(set(header)) < len(header) or not set(REQUIRED_COLUMNS) <= set(header) <= allowed:
        return None  # the strict reader names the header's problem (or finds it elsewhere)
    values = quick_csv_columns(text, header, {**NUMERIC_COLUMNS, ROLE_COLUMN: "text"})
    if values is None or len(values["frame"]) < MIN_ROWS:
        return None
    for column in ("x", "y"):
        if not (np.abs(values[column]) <= MAX_COORDINATE).all():  # NaN too
            return None
    if not np.isfinite(values["frame"]).all():
        return None
    if first_repeat(values["frame"], values["agent_id"]) is not None:
        return None
    robot_ids: frozenset[int] = frozenset()
    if ROLE_COLUMN in header:
        roles = values[ROLE_COLUMN]
        is_robot = roles == "robot"
        if not (is_robot | (roles == "human")).all():
            return None
        if first_role_change(values["agent_id"], is_robot) is not None:
            return None
        robot_ids = frozenset(int(a) for a in np.unique(values["agent_id"][is_robot]))
    return Tracks(
        values["agent_id"], values["frame"] / fps, values["x"], values["y"], robot_ids, name
    )


def _check_fps(fps: float, name: str) -> float:
    is_number = isinstance(fps, int | float) and not isinstance(fps, bool)
    if not (is_number and math.isfinite(fps) and fps > 0):
        raise DataFormatError(
            f"frame rate must be a positive finite number, got {fps!r}", file=name, field="fps"
        )
    return float(fps)


def _check_header(header: list[str], line: int, name: str) -> tuple[str, ...]:
    allowed = (*REQUIRED_COLUMNS, ROLE_COLUMN)
    if not set(header) & set(allowed):
        hint = ""
        if len(header) == 1 and (";" in header[0] or "\t" in header[0]):
            hint = "; columns must be separated by commas"
        raise DataFormatError(
            f"no header row: the first line must name the columns "
            f"{','.join(REQUIRED_COLUMNS)}[,{ROLE_COLUMN}], got {','.join(header)!r}{hint}",
            file=name,
            line=line,
        )
    for position, column in enumerate(header):
        if column in header[:position]:
            raise DataFormatError("column appears twice", file=name, line=line, field=column)
        if column not in allowed:
            raise DataFormatError(
                f"unknown column (allowed: {', '.join(allowed)})",
                file=name,
                line=line,
                field=column,
            )
    for column in REQUIRED_COLUMNS:
        if column not in header:
            raise DataFormatError("missing column", file=name, line=line, field=column)
    return tuple(header)
