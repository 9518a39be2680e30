"""Trajectory data: readers -> tracks -> samples -> domains."""
