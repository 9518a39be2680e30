"""SIT text: `frame class id x y yaw` per line at 10 Hz; class `husky` is the robot."""

from __future__ import annotations

from pathlib import Path

from immp_core.data.readers.parsing import Rows, load_text, whitespace_fields
from immp_core.data.tracks import Tracks

COLUMNS = ("frame", "class", "id", "x", "y", "yaw")
FRAMES_PER_SECOND = 10.0
ROBOT_CLASS = "husky"


def read_sit(path: str | Path) -> Tracks:
    """One SIT file; every class other than `husky` is a human. t = frame / 10."""
    file = str(path)
    rows = Rows.build(whitespace_fields(load_text(path, file)), COLUMNS, file)
    # Yaw is unused, but a non-number there still means a broken file.
    values = rows.convert({"frame": "int", "id": "int", "x": "float", "y": "float", "yaw": "float"})
    rows.check_unique("frame", values["frame"], "id", values["id"])
    robot_ids = rows.robot_ids("id", values["id"], rows.text("class") == ROBOT_CLASS, "class")
    rows.check_enough()
    return Tracks(
        values["id"],
        values["frame"] / FRAMES_PER_SECOND,
        values["x"],
        values["y"],
        robot_ids,
        Path(path).name,
    )
