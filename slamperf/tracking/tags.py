"""Tags that say where a run came from: code, data, SLAM, scheduler.

All slamperf tags are ``slamperf.*``; figures and the results table select runs by them:

- ``slamperf.kind``: ``launch`` (a grid's parent run) or ``config`` (one configuration).
- ``slamperf.config_hash``: :func:`slamperf.config.config_hash` of the resolved config;
  a requeued task finds its run by it.
- ``slamperf.grid_hash``: the same for a grid launch (parent runs).
- ``slamperf.experiment_group``: ``exp1`` | ``exp2`` | ``exp3`` (the paper's experiments).
- ``slamperf.freeze``: name of the freezing configuration (``frozen`` is Experiment 1's
  baseline); ``slamperf.loss``: ``ce`` | ``emd2``; ``slamperf.split``; ``slamperf.hypothesis``.
- ``slamperf.input``: ``stereo`` | ``lidar`` | ``stereo+lidar`` (``train.model.input``).
- ``slamperf.git_commit``, ``slamperf.git_dirty`` (``true``/``false``).
- ``slamperf.slurm_job_id``, ``slamperf.slurm_array_job_id``, ``slamperf.slurm_array_task_id``,
  ``slamperf.node``.
- ``slamperf.labels_sha256`` (the label sidecar's bytes), ``slamperf.label_provenance_sha256``
  and ``slamperf.dataset_sha256`` (from the sidecar's ``provenance``), ``slamperf.slam_backend``,
  ``slamperf.slam_image``, ``slamperf.slam_image_digest`` (from a SLAM ``run.json``).
"""

from __future__ import annotations

import hashlib
import os
import socket
import subprocess
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from slamperf.config import canonical_json
from slamperf.errors import TrackingError
from slamperf.label.table import read_sidecar
from slamperf.slam.contract import read_run_info

PREFIX = "slamperf."
MAX_TAG_VALUE = 8000  # MLflow 3.18 accepts 8000 characters per tag value
_SLURM_VARS = {
    "SLURM_JOB_ID": "slurm_job_id",
    "SLURM_ARRAY_JOB_ID": "slurm_array_job_id",
    "SLURM_ARRAY_TASK_ID": "slurm_array_task_id",
    "SLURMD_NODENAME": "node",
}
_REPO = Path(__file__).resolve().parents[2]


def sha256_text(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


def git_tags(repo: Path = _REPO) -> dict[str, str]:
    """Commit and dirty flag of the checkout that holds ``repo`` (``unknown`` outside git)."""

    def git(*args: str) -> str | None:
        try:
            done = subprocess.run(
                ["git", "-C", str(repo), *args], capture_output=True, text=True, timeout=20
            )
        except (OSError, subprocess.TimeoutExpired):
            return None
        return done.stdout.strip() if done.returncode == 0 else None

    commit = git("rev-parse", "HEAD")
    if commit is None:
        return {f"{PREFIX}git_commit": "unknown", f"{PREFIX}git_dirty": "unknown"}
    status = git("status", "--porcelain", "--untracked-files=no")
    dirty = "unknown" if status is None else str(bool(status)).lower()
    return {f"{PREFIX}git_commit": commit, f"{PREFIX}git_dirty": dirty}


def slurm_tags(environ: Mapping[str, str] | None = None) -> dict[str, str]:
    """SLURM job/array/task ids, the attempt and the node, from the task's environment.

    ``slurm_restart_count``: which attempt of a requeued job last logged into the run (SLURM
    sets ``SLURM_RESTART_COUNT`` from the first requeue on; 0 before), always set inside a job
    so a rerun's new job does not keep an earlier job's count. Outside SLURM only
    ``slamperf.node`` is set (the host name) so a run's machine is known.
    """
    env = os.environ if environ is None else environ
    tags = {f"{PREFIX}{name}": env[var] for var, name in _SLURM_VARS.items() if env.get(var)}
    if env.get("SLURM_JOB_ID"):
        tags[f"{PREFIX}slurm_restart_count"] = env.get("SLURM_RESTART_COUNT") or "0"
    tags.setdefault(f"{PREFIX}node", socket.gethostname())
    return tags


def label_tags(sidecar: Path) -> dict[str, str]:
    """Provenance of the label set, from the label table's JSON sidecar.

    ``labels_sha256`` hashes the sidecar bytes (edges, counts and provenance all at once);
    ``label_provenance_sha256`` hashes its ``provenance`` object canonically; a
    ``provenance.dataset_sha256`` (or ``dataset_hash``) is copied as ``dataset_sha256``.
    """
    data = read_sidecar(sidecar)
    if data is None:
        raise TrackingError(f"{sidecar}: label sidecar not found")
    tags = {f"{PREFIX}labels_sha256": hashlib.sha256(Path(sidecar).read_bytes()).hexdigest()}
    provenance = data.get("provenance")
    if isinstance(provenance, Mapping):
        tags[f"{PREFIX}label_provenance_sha256"] = sha256_text(canonical_json(provenance))
        for key in ("dataset_sha256", "dataset_hash"):
            if isinstance(provenance.get(key), str):
                tags[f"{PREFIX}dataset_sha256"] = provenance[key]
                break
    return tags


def slam_tags(run_json: Path) -> dict[str, str]:
    """SLAM backend, image and image digest from a SLAM run's ``run.json`` (keys as found)."""
    data = read_run_info(run_json)
    tags = {}
    for key in ("backend", "runtime", "image", "image_digest"):
        if data.get(key) not in (None, ""):
            tags[f"{PREFIX}slam_{key}"] = str(data[key])
    return tags


def clean(tags: Mapping[str, Any]) -> dict[str, str]:
    """Tags as MLflow stores them: string values within the length limit."""
    return {str(k): str(v)[:MAX_TAG_VALUE] for k, v in tags.items() if v is not None}
