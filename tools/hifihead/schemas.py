"""JSON Schemas in ``data_schema/``: one per JSON artefact, named by its ``format`` field.

A format name ``hifihead.NAME/V`` lives in ``data_schema/NAME.vV.schema.json``; the config
schema is ``data_schema/config.schema.json``.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Callable
from functools import cache
from pathlib import Path
from typing import Any

import jsonschema

from .errors import InputError

SCHEMA_DIR = Path(os.environ.get("HIFIHEAD_SCHEMA_DIR", Path(__file__).resolve().parents[2] / "data_schema"))

_FORMAT_RE = re.compile(r"^hifihead\.([a-z0-9-]+)/(\d+)$")


def schema_path(format_name: str) -> Path:
    """Path of the schema file for a format name such as ``hifihead.capture/1``."""
    m = _FORMAT_RE.match(format_name)
    if not m:
        raise ValueError(f"not a hifihead format name: {format_name!r}")
    return SCHEMA_DIR / f"{m.group(1)}.v{m.group(2)}.schema.json"


def _simple_check(schema: Any) -> Callable[[Any], bool] | None:
    """A plain-Python test for a subschema made only of ``type`` (null, boolean, integer,
    number, string, array), ``items``, ``minItems`` and ``maxItems``, else None. The test
    returning True means the instance is valid; False means "ask jsonschema" (never "invalid"),
    so errors are jsonschema's own."""
    if not isinstance(schema, dict) or not schema.keys() <= {"type", "items", "minItems", "maxItems"}:
        return None
    types = schema.get("type", [])
    types = {types} if isinstance(types, str) else set(types)
    if not types or not types <= set(_TYPE_TESTS) | {"array"}:
        return None
    if "array" in types:
        item = _simple_check(schema["items"]) if "items" in schema else (lambda x: True)
        if item is None:
            return None
        lo, hi = schema.get("minItems", 0), schema.get("maxItems", float("inf"))
    elif schema.keys() - {"type"}:
        return None
    tests = tuple(_TYPE_TESTS[t] for t in types - {"array"})

    def check(x: Any) -> bool:
        if type(x) is list and "array" in types:
            return lo <= len(x) <= hi and all(map(item, x))
        return any(t(x) for t in tests)
    return check


_TYPE_TESTS = {"null": lambda x: x is None, "boolean": lambda x: type(x) is bool,
               "integer": lambda x: type(x) is int, "number": lambda x: type(x) in (int, float),
               "string": lambda x: type(x) is str}


def _items(validator, items, instance, schema):
    """jsonschema's ``items`` with a fast path for long arrays of simple items (the views'
    per-landmark points: ~5 k arrays, 0.25 s with the generic descent, 10 ms this way)."""
    if validator.is_type(instance, "array") and len(instance) > 8:
        check = _simple_check(items)
        if check is not None and all(map(check, instance[_prefix_len(schema):])):
            return
    yield from _GENERIC_ITEMS(validator, items, instance, schema)


def _prefix_len(schema: dict[str, Any]) -> int:
    return len(schema.get("prefixItems", ()))


_GENERIC_ITEMS = jsonschema.Draft202012Validator.VALIDATORS["items"]
_Validator = jsonschema.validators.extend(jsonschema.Draft202012Validator, {"items": _items})


@cache
def load_schema(path: Path) -> dict[str, Any]:
    # tests/test_schemas.py checks every schema against the meta-schema; doing it here again
    # cost each stage ~0.1 s
    with open(path) as f:
        return json.load(f)


def validate(obj: Any, schema_file: Path, source: str | Path | None = None) -> None:
    """Raise InputError naming ``source`` and the first violation when ``obj`` does not fit."""
    validator = _Validator(load_schema(schema_file))
    error = jsonschema.exceptions.best_match(validator.iter_errors(obj))
    if error is not None:
        where = "/".join(str(p) for p in error.absolute_path) or "(top level)"
        raise InputError(source, f"does not match {schema_file.name} at {where}: {error.message}")


def validate_format(obj: dict[str, Any], format_name: str, source: str | Path | None = None) -> None:
    """Validate an artefact against the schema its format name points to."""
    if obj.get("format") != format_name:
        raise InputError(source, f"format is {obj.get('format')!r}, expected {format_name!r}")
    validate(obj, schema_path(format_name), source)
