"""Validate a grid file against ``grid.schema.json#/$defs/spec`` (errors name the key path).

A grid file holds only what varies (``product``, ``hypotheses``); how to run it
(executor, throttle, template) belongs to the study config's ``grid`` section.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jsonschema

from slamperf.config import SCHEMA_DIR, read_yaml
from slamperf.errors import ConfigError


def _key_path(error: jsonschema.ValidationError) -> str:
    return ".".join(str(p) for p in error.absolute_path) or "(top level)"


def validate_spec(path: Path) -> dict[str, Any]:
    """Load the YAML grid file ``path``; raise :class:`ConfigError` naming every bad key."""
    data = read_yaml(path)
    schema = json.loads((SCHEMA_DIR / "grid.schema.json").read_text())
    spec = {"$defs": schema["$defs"], "$ref": "#/$defs/spec"}
    errors = sorted(
        jsonschema.Draft202012Validator(spec).iter_errors(data),
        key=lambda e: [str(p) for p in e.absolute_path],
    )
    if errors:
        lines = "\n".join(f"{path}: {_key_path(e)}: {e.message}" for e in errors)
        raise ConfigError(lines)
    return data
