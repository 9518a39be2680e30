"""What the core offers, described for users: its architectures and its merge methods.

Everything here is read from the core's registries (and the tuned budget jobs default
to), so a backbone or method added to the core is listed without touching the service.
"""

from __future__ import annotations

import inspect
import sys
from typing import Any

from immp_core.errors import UnknownNameError
from immp_core.merge import merge_method, merge_methods
from immp_core.merge.registry import MergeMethod, MethodParameter
from immp_core.models.registry import architecture_class, architectures, build
from service.errors import NotFoundError
from service.jobs.submit import job_defaults

JSON_TYPES = {"int": "integer", "float": "number", "str": "string", "bool": "boolean"}


def _summary(cls: type) -> str:
    """The first paragraph of the architecture's module docstring, on one line."""
    doc = inspect.getdoc(sys.modules[cls.__module__]) or inspect.getdoc(cls) or ""
    return " ".join(doc.split("\n\n", 1)[0].split())


def describe_architecture(name: str) -> dict[str, Any]:
    try:
        cls = architecture_class(name)
    except UnknownNameError as exc:
        raise NotFoundError(exc.message, code="architecture_not_found") from exc
    model = build(name)  # the default config; group membership is the same for any size
    groups: dict[str, list[str]] = {}
    for parameter, group in model.module_groups().items():
        groups.setdefault(group.value, []).append(parameter)
    return {
        "name": name,
        "summary": _summary(cls),
        "components": list(cls.stages),
        "module_groups": groups,
        "default_config": model.config_dict(),
    }


def list_architectures() -> list[dict[str, Any]]:
    return [describe_architecture(name) for name in architectures()]


def parameter_schema(parameter: MethodParameter) -> dict[str, Any]:
    """JSON schema of one declared parameter."""
    schema: dict[str, Any]
    number: dict[str, Any] = {"type": "number" if parameter.kind == "floats" else None}
    if parameter.minimum is not None:
        number["minimum"] = parameter.minimum
    if parameter.maximum is not None:
        number["maximum"] = parameter.maximum
    if parameter.kind == "floats":
        schema = {"type": "array", "items": number, "minItems": 1}
        if parameter.max_items is not None:
            schema["maxItems"] = parameter.max_items
    else:
        schema = {**number, "type": JSON_TYPES[parameter.kind]}
    if parameter.choices:
        schema["enum"] = list(parameter.choices)
    if parameter.optional:
        schema = {"anyOf": [schema, {"type": "null"}]}
    return {**schema, "default": parameter.default, "description": parameter.help}


def _method_out(method: MergeMethod) -> dict[str, Any]:
    return {
        "name": method.name,
        "summary": method.summary,
        "reference": method.reference,
        "learned": method.learned,
        "parameters": {
            "type": "object",
            "properties": {p.name: parameter_schema(p) for p in method.declared()},
            "additionalProperties": False,
        },
        "job_defaults": {
            architecture: job_defaults(method.name, architecture)
            for architecture in architectures()
        },
    }


def describe_merge_method(name: str) -> dict[str, Any]:
    try:
        method = merge_method(name)
    except UnknownNameError as exc:
        raise NotFoundError(exc.message, code="merge_method_not_found") from exc
    return _method_out(method)


def list_merge_methods() -> list[dict[str, Any]]:
    return [_method_out(merge_method(name)) for name in merge_methods()]
