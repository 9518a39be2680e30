"""THÖR CSV without header: `time_s, person_id, x_m, y_m, speed_m_s, motion_angle_rad`.

Each track is sampled about 0.41 s apart on its own clock, so times are kept raw here;
`immp_core.data.tracks.to_grid` puts all tracks of a run onto one 0.4 s grid.
"""

from __future__ import annotations

from pathlib import Path

from immp_core.data.readers.parsing import Rows, csv_fields, load_text
from immp_core.data.tracks import Tracks

COLUMNS = ("time_s", "person_id", "x_m", "y_m", "speed_m_s", "motion_angle_rad")


def read_thor(path: str | Path) -> Tracks:
    """One THÖR run as human tracks (the robot is not in these files); raw times."""
    file = str(path)
    rows = Rows.build(csv_fields(load_text(path, file), file), COLUMNS, file)
    # Speed and angle are unused, but a non-number there still means a broken file.
    values = rows.convert(
        {
            "time_s": "float",
            "person_id": "int",
            "x_m": "float",
            "y_m": "float",
            "speed_m_s": "float",
            "motion_angle_rad": "float",
        }
    )
    rows.check_unique("time_s", values["time_s"], "person_id", values["person_id"])
    rows.check_enough()
    return Tracks(
        values["person_id"],
        values["time_s"],
        values["x_m"],
        values["y_m"],
        frozenset(),
        Path(path).name,
    )
