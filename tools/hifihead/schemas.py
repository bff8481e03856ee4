"""JSON Schemas in ``data_schema/``: one per JSON artefact, named by its ``format`` field.

A format name ``hifihead.NAME/V`` lives in ``data_schema/NAME.vV.schema.json``; the config
schema is ``data_schema/config.schema.json``.
"""

from __future__ import annotations

import json
import numbers
import operator
import os
import re
from collections.abc import Callable, Mapping, Sequence
from functools import cache
from pathlib import Path
from typing import Any

from .errors import InputError

SCHEMA_DIR = Path(os.environ.get("HIFIHEAD_SCHEMA_DIR", Path(__file__).resolve().parents[2] / "data_schema"))

_FORMAT_RE = re.compile(r"^hifihead\.([a-z0-9-]+)/(\d+)$")


def schema_path(format_name: str) -> Path:
    """Path of the schema file for a format name such as ``hifihead.capture/1``."""
    m = _FORMAT_RE.match(format_name)
    if not m:
        raise ValueError(f"not a hifihead format name: {format_name!r}")
    return SCHEMA_DIR / f"{m.group(1)}.v{m.group(2)}.schema.json"


@cache
def load_schema(path: Path) -> dict[str, Any]:
    # tests/test_schemas.py checks every schema against the meta-schema; doing it here again
    # cost each stage ~0.1 s
    with open(path) as f:
        return json.load(f)


def validate(obj: Any, schema_file: Path, source: str | Path | None = None) -> None:
    """Raise InputError naming ``source`` and the first violation when ``obj`` does not fit.

    A document is first tested by the schema's compiled check (:func:`compile_check`, plain
    Python); jsonschema, whose import costs a stage ~0.1 s and whose descent 30-150 ms on the
    views' and the head's documents, runs only when that test fails (or cannot be made), and
    names the violation."""
    schema = load_schema(schema_file)
    check = _compiled(schema_file)
    if check is not None and check(obj):
        return
    import jsonschema

    error = jsonschema.exceptions.best_match(jsonschema.Draft202012Validator(schema).iter_errors(obj))
    if error is not None:
        where = "/".join(str(p) for p in error.absolute_path) or "(top level)"
        raise InputError(source, f"does not match {schema_file.name} at {where}: {error.message}")


# -- the compiled check: JSON Schema 2020-12 for the keywords data_schema/ uses -------------

class Unsupported(ValueError):
    """A schema uses a keyword (or a form of one) that :func:`compile_check` does not compile."""


# keywords that never make an instance invalid (``format`` is an annotation in 2020-12 unless
# a format checker is asked for, as jsonschema does by default)
_ANNOTATIONS = {"$schema", "$id", "$comment", "$defs", "definitions", "title", "description", "default",
                "examples", "deprecated", "readOnly", "writeOnly", "format"}


@cache
def _compiled(path: Path) -> Callable[[Any], bool] | None:
    try:
        return compile_check(load_schema(path))
    except Unsupported:
        return None


def compile_check(schema: Any) -> Callable[[Any], bool]:
    """A function telling whether an instance is valid against ``schema`` (a root schema whose
    ``$ref`` point into itself), with jsonschema's Draft 2020-12 semantics: its types (an
    integral float is an integer, a bool is no number), its equality for ``const``, ``enum`` and
    ``uniqueItems`` (True is not 1), unanchored ``pattern`` search. Raises :class:`Unsupported`
    for keywords outside the set data_schema/ uses; tests/test_schemas.py compares it with
    jsonschema on generated documents of every schema."""
    refs: dict[str, Callable[[Any], bool]] = {}
    return _compile(schema, schema, refs)


def _is_number(x: Any) -> bool:
    return type(x) in (int, float) or (isinstance(x, numbers.Number) and not isinstance(x, bool))


def _is_integer(x: Any) -> bool:
    if type(x) is int:
        return True
    if isinstance(x, bool):
        return False
    return x.is_integer() if isinstance(x, float) else isinstance(x, int)


_TYPES: dict[str, Callable[[Any], bool]] = {
    "null": lambda x: x is None, "boolean": lambda x: isinstance(x, bool), "integer": _is_integer,
    "number": _is_number, "string": lambda x: isinstance(x, str), "array": lambda x: isinstance(x, list),
    "object": lambda x: isinstance(x, dict)}


def _equal(a: Any, b: Any) -> bool:
    """JSON equality as jsonschema's: no bool equals a number; sequences and mappings by element."""
    if a is b:
        return True
    if isinstance(a, str) or isinstance(b, str):
        return a == b
    if isinstance(a, Sequence) and isinstance(b, Sequence):
        return len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b))
    if isinstance(a, Mapping) and isinstance(b, Mapping):
        return a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    if isinstance(a, bool) or isinstance(b, bool):
        return isinstance(a, bool) and isinstance(b, bool) and a == b
    return a == b


def _compile(schema: Any, root: dict, refs: dict) -> Callable[[Any], bool]:
    if schema is True:
        return lambda x: True
    if schema is False:
        return lambda x: False
    if not isinstance(schema, dict):
        raise Unsupported(f"schema {schema!r}")
    unknown = schema.keys() - _ANNOTATIONS - _KEYWORDS.keys()
    if unknown:
        raise Unsupported(", ".join(sorted(unknown)))
    tests = [_KEYWORDS[k](schema[k], schema, root, refs) for k in _ORDER if k in schema]
    tests = [t for t in tests if t is not None]
    if not tests:
        return lambda x: True
    if len(tests) == 1:
        return tests[0]
    return lambda x: all(t(x) for t in tests)


def _type(value, schema, root, refs):
    names = [value] if isinstance(value, str) else list(value)
    if not set(names) <= _TYPES.keys():
        raise Unsupported(f"type {value!r}")
    if len(names) == 1:
        return _TYPES[names[0]]
    tests = [_TYPES[n] for n in names]
    return lambda x: any(t(x) for t in tests)


def _const(value, schema, root, refs):
    return lambda x: _equal(x, value)


def _enum(value, schema, root, refs):
    if all(isinstance(v, str) for v in value):
        allowed = frozenset(value)
        return lambda x: isinstance(x, str) and x in allowed
    return lambda x: any(_equal(x, v) for v in value)


def _bound(fails):
    # written as jsonschema's failure tests, so that NaN passes every bound as it does there
    def make(value, schema, root, refs):
        if not _is_number(value):
            raise Unsupported(f"bound {value!r}")
        return lambda x: not _is_number(x) or not fails(x, value)
    return make


def _multiple_of(value, schema, root, refs):
    def test(x):
        if not _is_number(x):
            return True
        if isinstance(value, float):
            quotient = x / value
            try:
                return int(quotient) == quotient
            except OverflowError:
                return False
        return not x % value
    return test


def _pattern(value, schema, root, refs):
    search = re.compile(value).search
    return lambda x: not isinstance(x, str) or search(x) is not None


def _each(container: type):
    """``items`` (list) and ``propertyNames`` (dict: its keys): every element fits the subschema."""
    def make(value, schema, root, refs):
        sub = _compile(value, root, refs)
        return lambda x: not isinstance(x, container) or all(map(sub, x))
    return make


def _size(container: type, fails):
    """min/maxItems (list) and min/maxProperties (dict)."""
    def make(value, schema, root, refs):
        return lambda x: not isinstance(x, container) or not fails(len(x), value)
    return make


def _unique_items(value, schema, root, refs):
    if not value:
        return None
    return lambda x: not isinstance(x, list) or all(not _equal(a, b) for i, a in enumerate(x) for b in x[i + 1:])


def _contains(value, schema, root, refs):
    if "minContains" in schema or "maxContains" in schema:
        raise Unsupported("minContains/maxContains")
    item = _compile(value, root, refs)
    return lambda x: not isinstance(x, list) or any(map(item, x))


def _properties(value, schema, root, refs):
    subs = [(k, _compile(v, root, refs)) for k, v in value.items()]

    def test(x):
        if not isinstance(x, dict):
            return True
        for k, sub in subs:
            if k in x and not sub(x[k]):
                return False
        return True
    return test


def _pattern_properties(value, schema, root, refs):
    subs = [(re.compile(p).search, _compile(v, root, refs)) for p, v in value.items()]
    return lambda x: not isinstance(x, dict) or all(sub(v) for k, v in x.items() for search, sub in subs
                                                    if search(k))


def _additional_properties(value, schema, root, refs):
    known = frozenset(schema.get("properties", ()))
    patterns = [re.compile(p).search for p in schema.get("patternProperties", ())]
    sub = _compile(value, root, refs)

    def test(x):
        if not isinstance(x, dict):
            return True
        return all(sub(v) for k, v in x.items() if k not in known and not any(s(k) for s in patterns))
    return test


def _required(value, schema, root, refs):
    return lambda x: not isinstance(x, dict) or all(k in x for k in value)


def _one_of(value, schema, root, refs):
    subs = [_compile(v, root, refs) for v in value]
    return lambda x: sum(1 for sub in subs if sub(x)) == 1


def _any_of(value, schema, root, refs):
    subs = [_compile(v, root, refs) for v in value]
    return lambda x: any(sub(x) for sub in subs)


def _all_of(value, schema, root, refs):
    subs = [_compile(v, root, refs) for v in value]
    return lambda x: all(sub(x) for sub in subs)


def _not(value, schema, root, refs):
    sub = _compile(value, root, refs)
    return lambda x: not sub(x)


def _ref(value, schema, root, refs):
    if not isinstance(value, str) or not value.startswith("#"):
        raise Unsupported(f"$ref {value!r}")
    if value not in refs:
        target: Any = root
        for part in filter(None, value[1:].split("/")):
            part = part.replace("~1", "/").replace("~0", "~")
            try:
                target = target[int(part) if isinstance(target, list) else part]
            except (KeyError, IndexError, ValueError, TypeError):
                raise Unsupported(f"$ref {value!r}") from None
        compiled: list[Callable[[Any], bool]] = []
        refs[value] = lambda x: compiled[0](x)          # a recursive reference finds itself
        compiled.append(_compile(target, root, refs))
    return refs[value]


_KEYWORDS = {
    "type": _type, "const": _const, "enum": _enum,
    "minimum": _bound(operator.lt), "maximum": _bound(operator.gt),
    "exclusiveMinimum": _bound(operator.le), "exclusiveMaximum": _bound(operator.ge),
    "multipleOf": _multiple_of, "pattern": _pattern,
    "items": _each(list), "minItems": _size(list, operator.lt), "maxItems": _size(list, operator.gt),
    "uniqueItems": _unique_items,
    "contains": _contains,
    "required": _required, "properties": _properties, "patternProperties": _pattern_properties,
    "additionalProperties": _additional_properties, "propertyNames": _each(dict),
    "minProperties": _size(dict, operator.lt), "maxProperties": _size(dict, operator.gt),
    "oneOf": _one_of, "anyOf": _any_of, "allOf": _all_of, "not": _not, "$ref": _ref,
}
# cheap tests first: a wrong type fails before a descent into the properties
_ORDER = ("type", "const", "enum", "required", "minimum", "maximum", "exclusiveMinimum", "exclusiveMaximum",
          "multipleOf", "pattern", "minItems", "maxItems", "minProperties", "maxProperties", "properties",
          "patternProperties", "additionalProperties", "propertyNames", "items", "uniqueItems", "contains",
          "$ref", "allOf", "anyOf", "oneOf", "not")
assert set(_ORDER) == _KEYWORDS.keys()


def validate_format(obj: dict[str, Any], format_name: str, source: str | Path | None = None) -> None:
    """Validate an artefact against the schema its format name points to."""
    if obj.get("format") != format_name:
        raise InputError(source, f"format is {obj.get('format')!r}, expected {format_name!r}")
    validate(obj, schema_path(format_name), source)
