"""Every schema is a valid JSON Schema, and config.yaml fits its schema."""

from __future__ import annotations

import json
import re

import jsonschema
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


def test_long_simple_arrays_are_checked_like_jsonschema(tmp_path):
    """The fast path for long arrays of simple items (schemas._items) accepts what
    jsonschema accepts and leaves the errors to jsonschema (same message, same place)."""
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
