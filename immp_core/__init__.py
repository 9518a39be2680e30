"""IMMP: interaction-merged motion planning, the method library (no HTTP, no SQL)."""

OBS_STEPS = 8
PRED_STEPS = 12
STEP_SECONDS = 0.4
