"""JSON Schemas in ``data_schema/``: one per JSON artefact, named by its ``format`` field.

A format name ``hifihead.NAME/V`` lives in ``data_schema/NAME.vV.schema.json``; the config
schema is ``data_schema/config.schema.json``.
"""

from __future__ import annotations

import json
import os
import re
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


@cache
def load_schema(path: Path) -> dict[str, Any]:
    with open(path) as f:
        schema = json.load(f)
    jsonschema.Draft202012Validator.check_schema(schema)
    return schema


def validate(obj: Any, schema_file: Path, source: str | Path | None = None) -> None:
    """Raise InputError naming ``source`` and the first violation when ``obj`` does not fit."""
    validator = jsonschema.Draft202012Validator(load_schema(schema_file))
    error = jsonschema.exceptions.best_match(validator.iter_errors(obj))
    if error is not None:
        where = "/".join(str(p) for p in error.absolute_path) or "(top level)"
        raise InputError(source, f"does not match {schema_file.name} at {where}: {error.message}")


def validate_format(obj: dict[str, Any], format_name: str, source: str | Path | None = None) -> None:
    """Validate an artefact against the schema its format name points to."""
    if obj.get("format") != format_name:
        raise InputError(source, f"format is {obj.get('format')!r}, expected {format_name!r}")
    validate(obj, schema_path(format_name), source)
