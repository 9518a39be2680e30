"""Config checks that run before any module is built: value types, and size bounds.

A config comes from a checkpoint header or a caller, so it is checked field by field
before it sizes a model: a hostile `{"layers": 20000}` must cost nothing to refuse.
Each config class lists its width and depth fields; `ModelLimits` bounds them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class ModelLimits:
    """The largest model a config may describe (the service reads these from settings)."""

    max_width: int = 1024  # hidden sizes and feed-forward widths
    max_depth: int = 16  # stacked layers


def positive_int(name: str, value: Any) -> None:
    """Refuse anything but an integer >= 1 (booleans included), naming the field."""
    if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise ValueError(f"config '{name}' must be an integer >= 1, got {value!r}")


def non_negative_float(name: str, value: Any) -> None:
    """Refuse anything but a finite number >= 0, naming the field."""
    if (
        not isinstance(value, int | float)
        or isinstance(value, bool)
        or not math.isfinite(value)
        or value < 0
    ):
        raise ValueError(f"config '{name}' must be a finite number >= 0, got {value!r}")


def check_size(config: Any, limits: ModelLimits) -> None:
    """Refuse a config whose width or depth fields exceed `limits`, before building."""
    bounds = [(name, limits.max_width) for name in config.width_fields]
    bounds += [(name, limits.max_depth) for name in config.depth_fields]
    for name, maximum in bounds:
        value = getattr(config, name)
        if value > maximum:
            raise ValueError(f"config '{name}' is {value}, the limit is {maximum}")
