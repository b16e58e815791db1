"""Create the tracking store and the study's experiment once, before any task starts.

Why a separate step: concurrent jobs racing a fresh store corrupt its schema migration
(``duplicate column``, ``_alembic_tmp_*`` tables) and ``mlflow.set_experiment`` that loses a
creation race silently sends runs to the Default experiment (both seen with MLflow 3.18). So
the grid launcher calls :func:`init_store` once; tasks get the ``experiment_id`` explicitly.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import slamperf.tracking  # noqa: F401  (offline environment before mlflow is imported)
from slamperf.errors import TrackingError
from slamperf.paths import MLFLOW_ARTIFACTS, MLFLOW_DB
from slamperf.tracking.views import KIND_TAG, experiment_tags

if TYPE_CHECKING:
    import sqlalchemy as sa

log = logging.getLogger(__name__)

# The MLflow 3 UI opens such an experiment on its runs table ("Model training") with the
# headline metrics as columns, instead of the GenAI tracing overview (slamperf.tracking.views).
EXPERIMENT_TAGS = experiment_tags()

DEFAULT_STORE = Path(MLFLOW_DB)
DEFAULT_ARTIFACTS = Path(MLFLOW_ARTIFACTS)


def default_uri(root: Path | None = None) -> str:
    """SQLite URI of the default store, ``results/mlflow/mlflow.db`` under ``root`` (or cwd)."""
    base = (root or Path.cwd()).resolve()
    return sqlite_uri(base / DEFAULT_STORE)


def sqlite_uri(path: Path) -> str:
    """``sqlite:////abs/path`` for ``path`` (MLflow wants four slashes for absolute paths)."""
    return f"sqlite:///{Path(path).resolve()}"


def is_database_uri(uri: str) -> bool:
    """True for stores that MLflow opens with SQLAlchemy (and therefore migrates)."""
    return uri.split(":", 1)[0].split("+", 1)[0] in {"sqlite", "postgresql", "mysql", "mssql"}


def database_engine(uri: str) -> sa.Engine | None:
    """An engine on a database store, for the readers that query MLflow's tables in bulk
    (:mod:`slamperf.tracking.select`, :mod:`slamperf.tracking.merge`), else ``None``.

    No connection pool: each reader opens it for one pass and disposes of it after.
    """
    if not is_database_uri(uri):
        return None
    import sqlalchemy as sa

    return sa.create_engine(uri, poolclass=sa.pool.NullPool)


def _sqlite_path(uri: str) -> Path | None:
    if not uri.startswith("sqlite:///"):
        return None
    return Path(uri.removeprefix("sqlite:///"))


def _artifact_uri(location: str | Path | None, uri: str, experiment: str = "") -> str | None:
    """Absolute ``file://`` artifact root of an experiment.

    For a SQLite store the default is ``artifacts/<experiment>`` beside the database file
    (MLflow's own default, ``./mlruns``, is relative to whatever directory a task runs in).
    ``None`` means the server decides (``mlflow-artifacts:/`` when it proxies artifacts).
    """
    if location is None:
        db = _sqlite_path(uri)
        if db is None:
            return None
        safe = re.sub(r"[^A-Za-z0-9._-]+", "_", experiment) or "default"
        location = db.parent / "artifacts" / safe
    text = str(location)
    if "://" in text:
        return text
    path = Path(text).resolve()
    path.mkdir(parents=True, exist_ok=True)
    return path.as_uri()


@dataclass(frozen=True)
class StoreInfo:
    """What :func:`init_store` made or found."""

    tracking_uri: str
    experiment_id: str
    experiment_name: str
    artifact_location: str
    created: bool


def migrate(uri: str) -> None:
    """Create or upgrade a database store's schema (once, from one process).

    Opening a ``SqlAlchemyStore`` runs MLflow's own alembic migrations; doing it here, before
    tasks start, is what keeps concurrent tasks from racing it.
    """
    if not is_database_uri(uri):
        return
    db = _sqlite_path(uri)
    if db is not None:
        db.parent.mkdir(parents=True, exist_ok=True)
    from mlflow.store.tracking.sqlalchemy_store import SqlAlchemyStore

    try:
        store = SqlAlchemyStore(uri, _artifact_uri(None, uri) or "./mlruns")
    except Exception as err:
        raise TrackingError(f"{uri}: cannot open or migrate the tracking store: {err}") from err
    store.engine.dispose()


def init_store(uri: str, experiment: str, artifact_location: str | Path | None = None) -> StoreInfo:
    """Create (or find) the store at ``uri`` and the experiment ``experiment``.

    ``uri``: ``sqlite:////abs/file.db``, ``postgresql+psycopg://…`` or an ``http://`` tracking
    server. ``artifact_location``: a directory (made absolute) or URI; by default
    ``artifacts/`` next to a SQLite file, or the server's choice. Idempotent: an existing
    experiment is returned unchanged (its artifact location cannot be changed afterwards).
    """
    from mlflow import MlflowClient
    from mlflow.exceptions import MlflowException

    migrate(uri)
    client = MlflowClient(tracking_uri=uri)
    artifact = _artifact_uri(artifact_location, uri, experiment)
    try:
        found = client.get_experiment_by_name(experiment)
        created = False
        if found is None:
            try:
                client.create_experiment(
                    experiment, artifact_location=artifact, tags=EXPERIMENT_TAGS
                )
                created = True
            except MlflowException as err:
                # Another launcher won the creation race: take theirs.
                if err.error_code != "RESOURCE_ALREADY_EXISTS":
                    raise
            found = client.get_experiment_by_name(experiment)
    except MlflowException as err:
        raise TrackingError(f"{uri}: cannot create experiment {experiment!r}: {err}") from err
    if found is None:
        raise TrackingError(f"{uri}: experiment {experiment!r} vanished after creation")
    if found.lifecycle_stage != "active":
        raise TrackingError(
            f"{uri}: experiment {experiment!r} ({found.experiment_id}) is deleted; restore it "
            "with `mlflow experiments restore` or choose another name"
        )
    for key, value in EXPERIMENT_TAGS.items():
        # a kind the user chose in the UI stays; the view is ours, a newer one replaces it
        keep = key == KIND_TAG and key in found.tags
        if not keep and found.tags.get(key) != value:
            client.set_experiment_tag(found.experiment_id, key, value)
    if artifact and not created and found.artifact_location != artifact:
        log.warning(
            "experiment %r keeps its artifact location %s (asked for %s)",
            experiment,
            found.artifact_location,
            artifact,
        )
    return StoreInfo(uri, found.experiment_id, experiment, found.artifact_location, created)


def experiment_id(uri: str, name: str) -> str:
    """The id of the existing experiment ``name`` at ``uri``; never creates one."""
    from mlflow import MlflowClient

    found = MlflowClient(tracking_uri=uri).get_experiment_by_name(name)
    if found is None or found.lifecycle_stage != "active":
        raise TrackingError(
            f"{uri}: no experiment named {name!r}; create it first with "
            f"`slamperf mlflow init --tracking-uri {uri} --experiment {name}`"
        )
    return found.experiment_id
