"""Reference planners without learned parameters, evaluated with the same metrics as models."""
