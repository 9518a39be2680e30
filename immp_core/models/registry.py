"""Backbones by name: `build(architecture, config)` is the one way to make a planner."""

from __future__ import annotations

from typing import Any

from immp_core.errors import UnknownNameError
from immp_core.models.base import Planner

_ARCHITECTURES: dict[str, type[Planner]] = {}


def register(cls: type[Planner]) -> type[Planner]:
    _ARCHITECTURES[cls.architecture] = cls
    return cls


def _load_builtin() -> None:
    # Importing the modules runs their @register decorators.
    from immp_core.models import dipp, dtpp, gametheoretic  # noqa: F401


def architectures() -> list[str]:
    _load_builtin()
    return sorted(_ARCHITECTURES)


def architecture_class(name: str) -> type[Planner]:
    _load_builtin()
    if name not in _ARCHITECTURES:
        known = ", ".join(sorted(_ARCHITECTURES))
        raise UnknownNameError(f"unknown architecture '{name}' (known: {known})")
    return _ARCHITECTURES[name]


def build(name: str, config: dict[str, Any] | None = None) -> Planner:
    """A freshly initialised planner of architecture `name` (torch's global RNG seeds it)."""
    cls = architecture_class(name)
    try:
        cfg = cls.config_class(**(config or {}))
    except (TypeError, ValueError) as exc:
        raise UnknownNameError(f"bad config for architecture '{name}': {exc}") from exc
    return cls(cfg)
