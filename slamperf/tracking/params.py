"""Turn a resolved (nested) configuration into MLflow params.

MLflow params are flat strings of at most ``MAX_PARAM_VAL_LENGTH`` (6000) characters and
immutable once logged. Nested mappings become dotted keys (``train.lrs.fc8``); lists become
compact JSON; ``None`` becomes ``"null"`` so YAML/JSON readers round-trip it. A value over the
limit is cut and ends in :data:`TRUNCATED_MARK`; the full config is logged as an artifact too.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any

from slamperf.config import flatten

MAX_PARAM_VALUE = 6000  # mlflow.utils.validation.MAX_PARAM_VAL_LENGTH in MLflow 3.18
TRUNCATED_MARK = "…[truncated]"


def _text(value: Any) -> str:
    if isinstance(value, str):
        return value
    if isinstance(value, bool) or value is None:
        return json.dumps(value)
    if isinstance(value, int | float):
        return repr(value)
    return json.dumps(value, sort_keys=True, separators=(",", ":"), default=str)


def limit(value: str, max_len: int = MAX_PARAM_VALUE) -> str:
    """``value`` if it fits, else its head and :data:`TRUNCATED_MARK` within ``max_len``."""
    if len(value) <= max_len:
        return value
    return value[: max_len - len(TRUNCATED_MARK)] + TRUNCATED_MARK


def config_params(config: Mapping[str, Any]) -> dict[str, str]:
    """Params for MLflow, keys sorted: :func:`slamperf.config.flatten`, then each value as
    text (:func:`_text`) cut by :func:`limit`."""
    flat = flatten(config)
    return {key: limit(_text(flat[key])) for key in sorted(flat)}
