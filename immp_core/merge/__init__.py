"""Merging a checkpoint pool into one planner: task vectors, closed-form and learned methods."""

from immp_core.merge.registry import merge_method, merge_methods
from immp_core.merge.run import MergeResult, run_merge

__all__ = ["MergeResult", "merge_method", "merge_methods", "run_merge"]
