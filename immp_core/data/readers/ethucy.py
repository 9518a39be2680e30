"""ETH-UCY text: `frame ped_id x y` per line, tab or space separated, metres."""

from __future__ import annotations

from pathlib import Path

from immp_core.data.readers.parsing import Rows, load_text, whitespace_fields
from immp_core.data.tracks import Tracks

COLUMNS = ("frame", "ped_id", "x", "y")

# Frames are numbered at 25 fps video rate; annotations every 10 frames give the 0.4 s step.
FRAMES_PER_SECOND = 25.0


def read_ethucy(path: str | Path) -> Tracks:
    """One ETH-UCY file as pedestrian tracks (no robot); t = frame / 25."""
    file = str(path)
    rows = Rows.build(whitespace_fields(load_text(path, file)), COLUMNS, file)
    values = rows.convert({"frame": "int", "ped_id": "int", "x": "float", "y": "float"})
    rows.check_unique("frame", values["frame"], "ped_id", values["ped_id"])
    rows.check_enough()
    return Tracks(
        values["ped_id"],
        values["frame"] / FRAMES_PER_SECOND,
        values["x"],
        values["y"],
        frozenset(),
        Path(path).name,
    )
