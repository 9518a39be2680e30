"""Merge jobs: requests checked before queuing, an executor interface, spawned workers."""
