"""Planner backbones, one file each, registered by name."""
