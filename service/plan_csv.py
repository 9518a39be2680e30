"""The CSV of `immp plan`: histories in, plans out.

Histories: a header `scene,agent,step,x,y`, one row per observed point; `agent` is `ego`
for the scene's planning agent and any other label for a neighbour; `step` runs 0..7,
oldest first, 0.4 s apart, 7 = now; a point that was not observed has no row. Plans: a
header `scene,step,x,y`, steps 1..12 (0.4 s to 4.8 s ahead), in the histories' frame.
"""

from __future__ import annotations

import csv
import io
import math
from typing import Any

from immp_core import OBS_STEPS
from service.errors import InvalidInputError

HISTORY_COLUMNS = ("scene", "agent", "step", "x", "y")
PLAN_COLUMNS = ("scene", "step", "x", "y")
EGO = "ego"


def _problem(line: int, message: str) -> InvalidInputError:
    return InvalidInputError(f"histories CSV line {line}: {message}", code="invalid_histories")


def read_histories(text: str) -> tuple[list[str], list[dict[str, Any]]]:
    """Scene labels in first-seen order and their `/plan` scenes."""
    reader = csv.reader(io.StringIO(text))
    header = next(reader, None)
    if header is None or tuple(h.strip() for h in header) != HISTORY_COLUMNS:
        raise _problem(1, f"the header must be {','.join(HISTORY_COLUMNS)}, got {header}")
    points: dict[str, dict[str, list[list[float] | None]]] = {}
    for line, row in enumerate(reader, start=2):
        if not row:
            continue
        if len(row) != len(HISTORY_COLUMNS):
            raise _problem(line, f"needs {len(HISTORY_COLUMNS)} fields, got {len(row)}")
        scene, agent, step_text, x_text, y_text = (field.strip() for field in row)
        try:
            step = int(step_text)
        except ValueError:
            raise _problem(line, f"field 'step': not an integer: {step_text!r}") from None
        if not 0 <= step < OBS_STEPS:
            raise _problem(line, f"field 'step': {step} is outside 0..{OBS_STEPS - 1}")
        coordinates = []
        for name, text_value in (("x", x_text), ("y", y_text)):
            try:
                value = float(text_value)
            except ValueError:
                raise _problem(line, f"field '{name}': not a number: {text_value!r}") from None
            if not math.isfinite(value):
                raise _problem(line, f"field '{name}': not a finite number: {text_value!r}")
            coordinates.append(value)
        history = points.setdefault(scene, {}).setdefault(agent, [None] * OBS_STEPS)
        if history[step] is not None:
            raise _problem(line, f"scene {scene!r} agent {agent!r} step {step} given twice")
        history[step] = coordinates
    if not points:
        raise _problem(2, "no history rows")
    scenes = []
    for scene, agents in points.items():
        if EGO not in agents:
            raise InvalidInputError(
                f"histories CSV: scene {scene!r} has no agent '{EGO}'", code="invalid_histories"
            )
        neighbors = [{"history": h} for agent, h in agents.items() if agent != EGO]
        scenes.append({"ego_history": agents[EGO], "neighbors": neighbors})
    return list(points), scenes


def write_plans(labels: list[str], plans: list[list[list[float]]]) -> str:
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(PLAN_COLUMNS)
    for label, plan in zip(labels, plans, strict=True):
        for step, (x, y) in enumerate(plan, start=1):
            writer.writerow([label, step, f"{x:.6f}", f"{y:.6f}"])
    return out.getvalue()
