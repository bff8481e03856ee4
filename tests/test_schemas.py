"""Every schema is a valid JSON Schema, and config.yaml fits its schema."""

from __future__ import annotations

import functools
import json
import random
import re

import jsonschema
import numpy as np
import pytest
import yaml

from hifihead import schemas
from hifihead.errors import InputError

from conftest import REPO

SCHEMAS = sorted(schemas.SCHEMA_DIR.glob("*.schema.json"))


def test_schema_dir_is_populated():
    names = {p.name for p in SCHEMAS}
    assert {"config.schema.json", "capture.v1.schema.json", "model-package.v1.schema.json",
            "vertex-sets.v1.schema.json"} <= names


@pytest.mark.parametrize("path", SCHEMAS, ids=lambda p: p.name)
def test_schema_is_valid(path):
    schema = json.loads(path.read_text())
    jsonschema.Draft202012Validator.check_schema(schema)
    if path.name != "config.schema.json":
        # versioned artefact schemas are found from their format names
        fmt = schema["properties"]["format"]["const"]
        assert schemas.schema_path(fmt) == path and schema["$id"] == fmt


def test_config_yaml_fits_schema():
    config = yaml.safe_load((REPO / "config.yaml").read_text())
    schemas.validate(config, schemas.SCHEMA_DIR / "config.schema.json", "config.yaml")


def test_bad_artefact_is_named():
    with pytest.raises(InputError, match=r"x\.json: does not match capture.v1.schema.json .*required"):
        schemas.validate_format({"format": "hifihead.capture/1"}, "hifihead.capture/1", "x.json")


def test_long_simple_arrays_get_jsonschemas_messages(tmp_path):
    """A document failing the compiled check is reported with jsonschema's own message and place."""
    schema = {"type": "object", "properties": {"p": {"type": "array", "items": {
        "type": ["array", "null"], "items": {"type": "number"}, "minItems": 2, "maxItems": 2}}}}
    path = tmp_path / "s.json"
    path.write_text(json.dumps(schema))
    good = {"p": [[0.5, 1], None] * 20}
    schemas.validate(good, path)
    assert jsonschema.Draft202012Validator(schema).is_valid(good)
    for bad, where in [({"p": [[0.5, 1]] * 30 + [[0.5, "x"]]}, "p/30/1"), ({"p": [[0.5, 1]] * 30 + [[1.0]]}, "p/30"),
                       ({"p": [[True, 1]] * 12}, "p/11/0")]:
        expected = jsonschema.exceptions.best_match(jsonschema.Draft202012Validator(schema).iter_errors(bad))
        assert "/".join(map(str, expected.absolute_path)) == where
        with pytest.raises(InputError, match=rf"at {where}: {re.escape(expected.message)}"):
            schemas.validate(bad, path, "x.json")


# -- the compiled check against jsonschema on generated documents -----------------------------

def _walk_strings(x):
    if isinstance(x, dict):
        for k, v in x.items():
            if k in ("const", "enum", "default") or isinstance(v, (dict, list)):
                yield from _walk_strings(v)
    elif isinstance(x, list):
        for v in x:
            yield from _walk_strings(v)
    elif isinstance(x, str):
        yield x


# strings to draw from: every const, enum and default string of the schemas, and some that
# fit their patterns (a pattern's node takes one that matches, when there is one)
_STRINGS = sorted({"", "x", "front", "0", "0001", "a-b_c.d", "subjects/0001", "subjects/0001/mesh.ply",
                   "subjects/0001/albedo.exr", "subjects/0001/normal.exr", "subjects/0001/params.json",
                   "color/000001.jpg", "depth/000001.exr", "confidence/000001.png", "f/color.png", "f/depth.exr",
                   "basis_identity.npy", "textures/albedo.png", "0" * 64, "hifihead.x/1", "albedo", "normal"}
                  | {v for p in SCHEMAS for v in _walk_strings(json.loads(p.read_text()))})
_ODD = [None, True, False, 0, 1, -1, 2.0, 0.5, -1e9, 1e9, float("nan"), "", "x", [], [1, "a"], {}, {"k": 1},
        np.float64(0.25), np.int64(3), np.float32(1.5)]


@functools.cache
def _fitting(pattern: str) -> list[str]:
    return [s for s in _STRINGS if re.search(pattern, s)]


def _draw(schema, root, rng, mutate):
    """A document drawn from ``schema``: mostly fitting it, each node replaced with an odd value
    with probability ``mutate``, objects sometimes missing a required key or with an extra one."""
    if schema is True or schema is False or rng.random() < mutate:
        return rng.choice(_ODD)
    while "$ref" in schema:
        target = root
        for part in schema["$ref"][2:].split("/"):
            target = target[part]
        schema = {**{k: v for k, v in schema.items() if k != "$ref"}, **target}
    for key in ("oneOf", "anyOf"):
        if key in schema:
            return _draw({**{k: v for k, v in schema.items() if k != key}, **rng.choice(schema[key])}, root, rng, mutate)
    if "const" in schema:
        return schema["const"]
    if "enum" in schema:
        return rng.choice(schema["enum"])
    types = schema.get("type", ["object"] if "properties" in schema else ["string"])
    kind = rng.choice([types] if isinstance(types, str) else types)
    if kind == "null":
        return None
    if kind == "boolean":
        return rng.random() < 0.5
    if kind in ("integer", "number"):
        lo = schema.get("minimum", schema.get("exclusiveMinimum", -5))
        hi = schema.get("maximum", schema.get("exclusiveMaximum", lo + 10))
        x = rng.uniform(lo, hi) if kind == "number" else \
            rng.randint(int(np.floor(lo)) + 1, max(int(np.floor(lo)) + 1, int(np.ceil(hi)) - 1))
        if "multipleOf" in schema:
            x = schema["multipleOf"] * max(1, round(x / schema["multipleOf"]))
        return x if rng.random() < 0.95 else rng.choice([lo, hi])     # the bounds themselves
    if kind == "string":
        return rng.choice(_fitting(schema.get("pattern", "")) or _STRINGS)
    if kind == "array":
        lo = schema.get("minItems", 0)
        n = rng.randint(lo, max(lo, min(schema.get("maxItems", lo + 3), lo + 3)))
        if schema.get("uniqueItems") and schema.get("items") == {"type": "string"}:
            return rng.sample(_STRINGS, n)
        items = [_draw(schema.get("items", True), root, rng, mutate) for _ in range(n)]
        if "contains" in schema:
            items.append(_draw(schema["contains"], root, rng, mutate))
        if schema.get("uniqueItems"):
            items = [x for i, x in enumerate(items) if x not in items[:i]]
        return items
    props = schema.get("properties", {})
    required = set(schema.get("required", ()))
    doc = {k: _draw(v, root, rng, mutate) for k, v in props.items() if k in required or rng.random() < 0.5}
    extra = schema.get("additionalProperties", True)
    for k in sorted(required - doc.keys()):
        doc[k] = _draw(extra if isinstance(extra, dict) else {}, root, rng, mutate)
    names = _fitting(schema.get("propertyNames", {}).get("pattern", ""))
    n_extra = max(schema.get("minProperties", 0) - len(doc), int(rng.random() < 0.5)) if extra is not False else 0
    for name in rng.sample(names, min(n_extra, len(names))):
        doc[name] = _draw(extra, root, rng, mutate)
    for pattern, sub in schema.get("patternProperties", {}).items():
        doc.update({s: _draw(sub, root, rng, mutate) for s in _fitting(pattern) if rng.random() < 0.5})
    if mutate and rng.random() < mutate and doc:
        if rng.random() < 0.5:
            del doc[rng.choice(sorted(doc))]
        else:
            doc["unexpected"] = 1
    return doc


@pytest.mark.parametrize("path", SCHEMAS, ids=lambda p: p.name)
def test_the_compiled_check_agrees_with_jsonschema(path):
    """Every schema compiles (so no stage needs jsonschema for a valid document), and the
    compiled check gives jsonschema's verdict on drawn documents, valid ones and ones with odd
    values (a bool for a number, an integral float for an integer, a missing key, ...)."""
    schema = json.loads(path.read_text())
    check = schemas.compile_check(schema)
    reference = jsonschema.Draft202012Validator(schema)
    rng = random.Random(path.name)
    verdicts = []
    for i in range(150):
        doc = _draw(schema, schema, rng, mutate=0.0 if i % 3 == 0 else 0.02)
        ok = reference.is_valid(doc)
        assert check(doc) == ok, (doc, next(reference.iter_errors(doc), None))
        verdicts.append(ok)
    assert any(verdicts) and not all(verdicts), f"{sum(verdicts)} of {len(verdicts)} valid"


def test_the_compiled_check_semantics():
    """The cases where Python's and JSON Schema's notions part."""
    check = schemas.compile_check({"type": "object", "properties": {
        "i": {"type": "integer"}, "c": {"const": 1}, "e": {"enum": [0, "a", [1]]},
        "u": {"type": "array", "uniqueItems": True}, "p": {"type": "string", "pattern": "b"},
        "r": {"$ref": "#/$defs/pos"}, "o": {"oneOf": [{"type": "number"}, {"type": "integer"}]}},
        "$defs": {"pos": {"type": "number", "exclusiveMinimum": 0}}})
    assert check({"i": 2.0}) and not check({"i": True}) and not check({"i": 2.5})
    assert check({"c": 1.0}) and not check({"c": True})
    assert check({"e": [1.0]}) and not check({"e": False}) and not check({"e": [True]})
    assert check({"u": [1, True]}) and not check({"u": [1, 1.0]})
    assert check({"p": "abc"}) and not check({"p": "ac"}) and not check({"p": 3})
    assert check({"r": 1e-9}) and not check({"r": 0}) and not check({"r": False})
    assert check({"r": float("nan")})                         # no bound fails NaN, as in jsonschema
    assert check({"o": 0.5}) and not check({"o": 1})          # 1 is a number and an integer
    with pytest.raises(schemas.Unsupported):
        schemas.compile_check({"minLength": 2})
    with pytest.raises(schemas.Unsupported):
        schemas.compile_check({"$ref": "other.json#/x"})
