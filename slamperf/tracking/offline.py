"""Keep MLflow from reaching the network.

Compute nodes have no network, and MLflow 3.18's telemetry thread once broke a request
offline (``KeyError: '_MLFLOW_TELEMETRY_SESSION_ID'``). The variables are set with
``setdefault`` so a user can still override them, and they are inherited by the ``mlflow
server``/``mlflow ui`` subprocesses that :mod:`slamperf.tracking.serve` starts.
"""

from __future__ import annotations

import os
from collections.abc import MutableMapping

OFFLINE_ENV: dict[str, str] = {
    # No usage telemetry (checked by mlflow.telemetry.utils.is_telemetry_disabled).
    "MLFLOW_DISABLE_TELEMETRY": "true",
    "DO_NOT_TRACK": "true",
    # No progress bars in SLURM logs for artifact up/downloads.
    "MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR": "false",
}


def make_offline(environ: MutableMapping[str, str] | None = None) -> None:
    """Set every variable of :data:`OFFLINE_ENV` that the caller has not set already."""
    env = os.environ if environ is None else environ
    for key, value in OFFLINE_ENV.items():
        env.setdefault(key, value)
