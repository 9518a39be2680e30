"""Merge methods as registered plugins: each declares its parameters, defaults and a reference.

A method is an instance of a `MergeMethod` subclass; variants of one idea (averaging and
task arithmetic, say) are configurations of one class, registered under their own names.
Every method also accepts the `COMMON_PARAMETERS` (batching and seed).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from immp_core.errors import InvalidParameterError, UnknownNameError
from immp_core.merge.context import MergeContext, MethodOutput

# Upper bounds shared by the methods' parameters: what a job may ask for at most. Work
# grows with epochs, candidates and batch size; a learning rate past 1 only diverges.
MAX_EPOCHS = 500
MAX_BATCH_SIZE = 4096
MAX_NEIGHBORS = 256
MAX_SEED = 2**31 - 1
MAX_LR = 1.0
MAX_GRID_POINTS = 64
MAX_LAMBDA = 100.0


@dataclass(frozen=True)
class MethodParameter:
    """One declared parameter; `kind` is "int", "float", "str", "bool" or "floats" (a list
    of at most `max_items`, each within `minimum` and `maximum`)."""

    name: str
    kind: str
    default: Any
    help: str
    choices: tuple[str, ...] | None = None
    minimum: float | None = None
    maximum: float | None = None
    max_items: int | None = None
    optional: bool = False  # None is accepted (and means "derive it", per the help text)

    def check(self, value: Any) -> Any:
        """`value` coerced to this parameter's kind, or InvalidParameterError."""
        if value is None:
            if self.optional:
                return None
            raise InvalidParameterError(f"parameter '{self.name}' needs a value")
        if self.kind == "floats":
            if not isinstance(value, list | tuple) or not value:
                raise InvalidParameterError(f"parameter '{self.name}' must be a non-empty list")
            if self.max_items is not None and len(value) > self.max_items:
                raise InvalidParameterError(
                    f"parameter '{self.name}' lists {len(value)} values, at most {self.max_items}"
                )
            return [self._number(v, float) for v in value]
        if self.kind == "str":
            if not isinstance(value, str) or (self.choices and value not in self.choices):
                known = ", ".join(self.choices or ())
                raise InvalidParameterError(
                    f"parameter '{self.name}' must be one of {known}, not {value!r}"
                )
            return value
        if self.kind == "bool":
            if not isinstance(value, bool):
                raise InvalidParameterError(
                    f"parameter '{self.name}' must be true or false, not {value!r}"
                )
            return value
        return self._number(value, int if self.kind == "int" else float)

    def _number(self, value: Any, kind: type) -> Any:
        ok = isinstance(value, int) if kind is int else isinstance(value, int | float)
        if isinstance(value, bool) or not ok or not math.isfinite(value):
            raise InvalidParameterError(
                f"parameter '{self.name}' must be a finite {kind.__name__}, not {value!r}"
            )
        if (self.minimum is not None and value < self.minimum) or (
            self.maximum is not None and value > self.maximum
        ):
            raise InvalidParameterError(
                f"parameter '{self.name}' must lie in [{self.minimum}, {self.maximum}], "
                f"not {value!r}"
            )
        return kind(value)


COMMON_PARAMETERS = (
    MethodParameter(
        "batch_size", "int", 128, "samples per batch", minimum=1, maximum=MAX_BATCH_SIZE
    ),
    MethodParameter(
        "max_neighbors",
        "int",
        None,
        "keep only the nearest neighbours per sample",
        minimum=1,
        maximum=MAX_NEIGHBORS,
        optional=True,
    ),
    MethodParameter(
        "seed",
        "int",
        0,
        "seed of batch order and initialisation",
        minimum=0,
        maximum=MAX_SEED,
    ),
)


class MergeMethod(ABC):
    """A way to turn theta_0 and the pool's task vectors into one planner's parameters."""

    name: str
    summary: str
    reference: str
    parameters: tuple[MethodParameter, ...]
    learned: bool  # True: reports learned weights per checkpoint and group

    def declared(self) -> tuple[MethodParameter, ...]:
        return self.parameters + COMMON_PARAMETERS

    def resolve(self, params: Mapping[str, Any] | None) -> dict[str, Any]:
        """Every declared parameter's value: the given one (checked) or its default."""
        declared = {p.name: p for p in self.declared()}
        unknown = sorted(set(params or {}) - set(declared))
        if unknown:
            raise UnknownNameError(
                f"merge method '{self.name}' has no parameter {', '.join(map(repr, unknown))} "
                f"(it takes: {', '.join(declared)})"
            )
        given = dict(params or {})
        return {
            name: p.check(given[name]) if name in given else p.default
            for name, p in declared.items()
        }

    @abstractmethod
    def run(self, context: MergeContext, params: dict[str, Any]) -> MethodOutput:
        """Merged parameters for `context` with resolved `params`."""


_METHODS: dict[str, MergeMethod] = {}


def register(method: MergeMethod) -> MergeMethod:
    _METHODS[method.name] = method
    return method


def _load_builtin() -> None:
    # Importing the modules registers their methods.
    from immp_core.merge import average, learned, task_arithmetic, ties  # noqa: F401


def merge_methods() -> list[str]:
    _load_builtin()
    return sorted(_METHODS)


def merge_method(name: str) -> MergeMethod:
    _load_builtin()
    if name not in _METHODS:
        known = ", ".join(sorted(_METHODS))
        raise UnknownNameError(f"unknown merge method '{name}' (known: {known})")
    return _METHODS[name]
