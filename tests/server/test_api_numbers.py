"""Every number in every request body refuses NaN, ±inf and huge values (issue 8 item 2).

The request bodies are found in the console's own OpenAPI schema (every model a
``requestBody`` refers to, nested models included); every numeric leaf (object properties,
dict values, list items at their minimum length) is set in turn to each bad value and the
body validated by the route's pydantic model, which is what FastAPI does with the parsed JSON
(Python's json accepts ``NaN`` and ``Infinity`` literals). The value must be refused with an
error located at its field. Other fields are left missing: their own "Field required" errors
do not count.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

import pytest
from pydantic import BaseModel, ValidationError

from server.app import create_app
from server.settings import load_settings

SPEC = create_app(load_settings(robot="twin", tracker="twin")).openapi()
COMPONENTS: dict[str, Any] = SPEC["components"]["schemas"]
BAD_FLOATS = (math.nan, math.inf, -math.inf, 1e308, -1e308)
BAD_INTS = (2**70, -(2**70), 2**63)


def _ref(schema: dict[str, Any]) -> dict[str, Any]:
    while "$ref" in schema:
        schema = COMPONENTS[schema["$ref"].rsplit("/", 1)[-1]]
    return schema


def _referenced(node: object, found: set[str]) -> set[str]:
    if isinstance(node, dict):
        if "$ref" in node:
            name = str(node["$ref"]).rsplit("/", 1)[-1]
            if name not in found:
                found.add(name)
                _referenced(COMPONENTS[name], found)
        for value in node.values():
            _referenced(value, found)
    elif isinstance(node, list):
        for value in node:
            _referenced(value, found)
    return found


def _leaves(schema: dict[str, Any], path: tuple[str, ...]) -> Iterator[tuple[tuple[str, ...], str]]:
    """(path, "number" | "integer") of every numeric leaf; "[]" = list items, "*" = dict values."""
    schema = _ref(schema)
    for sub in schema.get("anyOf", []) + schema.get("oneOf", []) + schema.get("allOf", []):
        yield from _leaves(sub, path)
    if schema.get("type") in ("number", "integer"):
        yield path, schema["type"]
    for key, sub in schema.get("properties", {}).items():
        yield from _leaves(sub, (*path, key))
    if isinstance(schema.get("additionalProperties"), dict):
        yield from _leaves(schema["additionalProperties"], (*path, "*"))
    if "items" in schema:
        yield from _leaves(schema["items"], (*path, "[]"))


def _body(schema: dict[str, Any], path: tuple[str, ...], value: object) -> object:
    """A body with only ``path`` set (to ``value``), lists at their minimum length."""
    schema = _ref(schema)
    for sub in schema.get("anyOf", []) + schema.get("oneOf", []):
        if sub.get("type") != "null":
            return _body(sub, path, value)
    if not path:
        return value
    head, rest = path[0], path[1:]
    if head == "[]":
        return [_body(schema["items"], rest, value) for _ in range(schema.get("minItems", 3))]
    if head == "*":
        examples = schema.get("examples") or [{}]
        key = next(iter(examples[0]), "nasion") if isinstance(examples[0], dict) else "nasion"
        return {key: _body(schema["additionalProperties"], rest, value)}
    return {head: _body(schema["properties"][head], rest, value)}


def _models() -> dict[str, type[BaseModel]]:
    def below(cls: type[BaseModel]) -> Iterator[type[BaseModel]]:
        for sub in cls.__subclasses__():
            yield sub
            yield from below(sub)

    return {c.__name__: c for c in below(BaseModel) if c.__module__.startswith("server.")}


def _cases() -> list[tuple[str, tuple[str, ...], object]]:
    bodies: set[str] = set()
    for operations in SPEC["paths"].values():
        for operation in operations.values():
            if "requestBody" in operation:
                _referenced(operation["requestBody"], bodies)
    models = _models()
    cases: list[tuple[str, tuple[str, ...], object]] = []
    for name in sorted(bodies):
        if name not in models:  # enums (Role) are components too
            assert "enum" in COMPONENTS[name], name
            continue
        for path, kind in _leaves(COMPONENTS[name], ()):
            for bad in BAD_INTS if kind == "integer" else BAD_FLOATS:
                cases.append((name, path, bad))
    return cases


CASES = _cases()


def test_the_walk_finds_the_numeric_fields_of_the_request_bodies() -> None:
    fields = {(name, path) for name, path, _ in CASES}
    assert ("MultiPoseRequest", ("distance_m",)) in fields
    assert ("ImportedCalibration", ("T_base_cam", "[]", "[]")) in fields
    assert ("NewRegistration", ("landmarks", "*", "[]")) in fields
    assert len(fields) >= 20


@pytest.mark.parametrize(("model", "path", "bad"), CASES, ids=repr)
def test_a_non_finite_or_out_of_range_number_is_refused_at_its_field(
    model: str, path: tuple[str, ...], bad: object
) -> None:
    body = _body(COMPONENTS[model], path, bad)
    with pytest.raises(ValidationError) as refused:
        _models()[model].model_validate(body)
    at_field = [e for e in refused.value.errors() if e["loc"][:1] == path[:1]]
    assert at_field, f"{model}.{'.'.join(path)} = {bad!r} accepted: {refused.value.errors()}"
    assert all(str(e["msg"]).strip() for e in at_field)
