"""IMMP: interaction-merged motion planning, the method library (no HTTP, no SQL)."""

OBS_STEPS = 8
PRED_STEPS = 12
STEP_SECONDS = 0.4
# Positions are metres in a local world frame; a larger coordinate is a unit or parsing
# error, and one near float32's range would overflow inside a model.
MAX_COORDINATE = 1e6
