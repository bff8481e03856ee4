"""Every schema is a valid JSON Schema, and config.yaml fits its schema."""

from __future__ import annotations

import json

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
