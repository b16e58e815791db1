"""Output-path safety: one rule for every command that writes, checked once before it runs.

The rule (issue 20), applied by :func:`check` from :func:`slamperf.cli.main` to the paths that
:mod:`slamperf.command_paths` reads off each command's parsed flags:

1. An output may not be, contain or lie inside any input of the same command
   (``label rpe GT EST --out EST`` would overwrite the estimate).
2. An output whose parent is a file cannot be made (refused before any work).
3. An existing output must be of the command's own kind: a file where a directory is written
   (``slam run --out FILE``), a directory where a file is written, or another kind of slamperf
   output (a checkpoint where an export goes, a sequence where a run goes) is refused, naming both.
4. An existing output of the command's own kind is replaced (every writing command is
   idempotent over its own outputs: same inputs, same result), except where the kind names the
   flag that allows it (a training run continues only with ``--resume``). Anything else that
   exists and is not empty, i.e. anything slamperf did not make, is never replaced.

"Made by slamperf" is recognised from each kind's layout (``run.json`` in a SLAM run, the
``frame,rpe_t,rpe_r`` header of an RPE CSV, ...): the formats between stages are documented in
docs/design.md, and a recogniser reads only a few bytes, never a whole output.
"""

from __future__ import annotations

import json
import re
import sqlite3
import zipfile
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from slamperf.errors import OutputError, TrackingError


def _head(path: Path, size: int = 4096) -> bytes:
    try:
        with path.open("rb") as fh:
            return fh.read(size)
    except OSError:
        return b""


def _first_line(path: Path) -> str:
    return _head(path).split(b"\n", 1)[0].decode("utf-8", "replace").strip()


def _json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _parquet_columns(path: Path) -> set[str]:
    if _head(path, 4) != b"PAR1":
        return set()
    import pyarrow.parquet as pq  # only when an existing parquet output is probed

    try:
        return set(pq.read_schema(path).names)
    except Exception:  # noqa: BLE001 -- any unreadable parquet is simply "not recognised"
        return set()


def _table_columns(path: Path) -> set[str]:
    """Column names of a CSV (first line) or parquet file; empty when neither."""
    if path.suffix == ".parquet":
        return _parquet_columns(path)
    return set(_first_line(path).split(","))


def _zip_names(path: Path) -> list[str]:
    try:
        with zipfile.ZipFile(path) as zf:
            return zf.namelist()
    except (OSError, zipfile.BadZipFile):
        return []


def is_mlflow_sqlite(path: Path) -> bool:
    """A SQLite file holding MLflow's tables (what ``slamperf mlflow init`` creates)."""
    if _head(path, 16) != b"SQLite format 3\x00":
        return False
    try:
        with sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True) as db:
            names = {r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    except sqlite3.Error:
        return False
    return {"experiments", "runs", "alembic_version"} <= names


def _has(*names: str) -> Callable[[Path], bool]:
    return lambda path: any((path / name).exists() for name in names)


def _children(pattern: str) -> Callable[[Path], bool]:
    regex = re.compile(pattern)
    return lambda path: any(regex.fullmatch(p.name) for p in path.iterdir())


@dataclass(frozen=True)
class Kind:
    """A kind of output: a file or a directory, recognised by its layout."""

    name: str
    directory: bool
    recognise: Callable[[Path], bool]
    #: flag (argparse dest) without which an existing output of this kind is not reused
    reuse_flag: str | None = None

    @property
    def noun(self) -> str:
        return f"{self.name} {'directory' if self.directory else 'file'}"

    @property
    def a_noun(self) -> str:
        return f"{'an' if self.name[0].lower() in 'aeiour' else 'a'} {self.noun}"


def _json_with(*keys: str) -> Callable[[Path], bool]:
    def recognise(path: Path) -> bool:
        data = _json(path)
        return isinstance(data, dict) and set(keys) <= set(data)

    return recognise


def _columns(*names: str) -> Callable[[Path], bool]:
    return lambda path: set(names) <= _table_columns(path)


def _line(pattern: str) -> Callable[[Path], bool]:
    return lambda path: re.fullmatch(pattern, _first_line(path)) is not None


def _is_export(path: Path) -> bool:
    """TorchScript (a zip with ``code/``) or ONNX (protobuf: field 1, ir_version, first)."""
    if path.suffix == ".onnx":
        return _head(path, 1) == b"\x08"
    return any("/code/" in n for n in _zip_names(path))


def _is_checkpoint(path: Path) -> bool:
    """``torch.save``'s zip: a ``data.pkl`` and no TorchScript ``code/``."""
    names = _zip_names(path)
    return any(n.endswith("/data.pkl") for n in names) and not any("/code/" in n for n in names)


def _is_image_check(path: Path) -> bool:
    data = _json(path)
    return isinstance(data, dict) and bool(data) and all(isinstance(v, str) for v in data.values())


def _is_sequence(path: Path) -> bool:
    return (path / "times.txt").is_file() and _has("image_0", "velodyne")(path)


def _is_cache(path: Path) -> bool:
    return any((child / "manifest.json").is_file() for child in path.iterdir())


def _only_logs(path: Path) -> bool:
    """Log files only: SLURM's ``<job>_<task>.out`` beside the workflow's own ``*.log``."""
    files = [child for child in path.iterdir() if not child.is_dir()]
    return bool(files) and all(child.suffix in (".out", ".err", ".log") for child in files)


def _is_artifact_store(path: Path) -> bool:
    return all(child.is_dir() for child in path.iterdir())


_KINDS = (
    # files
    Kind("rpe CSV", False, _line("frame,rpe_t,rpe_r")),
    Kind("label table", False, _columns("sequence", "frame", "rpe_t")),
    Kind("label sidecar", False, _json_with("split")),
    Kind("label noise report", False, _json_with("repeats", "sequences", "all")),
    Kind("label noise table", False, _columns("sequence", "frame", "labelled")),
    Kind("prediction table", False, _columns("frame", "latency_ms")),
    Kind("grid manifest", False, _columns("index", "id", "run_dir")),
    Kind("DBoW2 vocabulary", False, _line(r"\d+ \d+ \d+ \d+")),
    Kind("model export", False, _is_export),
    Kind("export summary JSON", False, _json_with("model", "format", "precision")),
    Kind("training checkpoint", False, _is_checkpoint),
    Kind("image check JSON", False, _is_image_check),
    Kind("grid summary JSON", False, _json_with("manifest", "job_id")),
    Kind("study summary", False, _line(r"study .*: done")),
    Kind("MLflow SQLite store", False, is_mlflow_sqlite),
    # directories
    Kind("KITTI sequence", True, _is_sequence),
    Kind("sequence root", True, _has("sequences", "poses")),
    Kind("SLAM run", True, _has("run.json")),
    Kind("preprocessing cache", True, _is_cache),
    Kind(
        "training run",
        True,
        _has("checkpoint.pt", "history.jsonl", "result.json", "config.resolved.yaml"),
        reuse_flag="resume",
    ),
    Kind("evaluation", True, _has("evaluation.json")),
    # an interrupted monitor run (a stream, no monitor.json) is one too: a rerun replaces it
    Kind("monitor run", True, _has("stream.csv")),
    Kind("label plots", True, _children(r".+_(errors|hist|noise)\.(png|pdf)")),
    Kind("figures", True, _has("results.csv", "results.md")),
    Kind("grid logs", True, _only_logs),
    Kind("artifact store", True, _is_artifact_store),
)
KINDS: dict[str, Kind] = {k.name: k for k in _KINDS}


def what_is(path: Path) -> str:
    """A short description of an existing path: the slamperf kind it has, else file/directory."""
    for kind in _KINDS:
        if kind.directory == path.is_dir() and kind.name != "artifact store" and _safe(kind, path):
            return kind.a_noun
    return "a directory" if path.is_dir() else "a file"


def _safe(kind: Kind, path: Path) -> bool:
    try:
        return bool(kind.recognise(path))
    except OSError:
        return False


@dataclass(frozen=True)
class Output:
    """One output path of a command: the flag it came from and its kind."""

    flag: str
    path: Path
    kind: Kind


@dataclass(frozen=True)
class Input:
    """One input path of a command and the flag it came from."""

    flag: str
    path: Path


def _relation(out: Path, inp: Path) -> str | None:
    if out == inp:
        return "is"
    if out.is_relative_to(inp):
        return "lies inside"
    if inp.is_relative_to(out):
        return "contains"
    return None


def _absolute(path: Path) -> Path:
    return path.expanduser().resolve()


def check(
    command: str,
    inputs: Iterable[Input],
    outputs: Iterable[Output],
    flags: dict[str, Any],
) -> None:
    """Refuse (OutputError naming both paths) any output that breaks the module's rule.

    ``flags``: the parsed arguments by dest (``reuse_flag`` of a kind is looked up there).
    """
    inputs, outputs = list(inputs), list(outputs)
    for out in outputs:
        for inp in inputs:
            relation = _relation(_absolute(out.path), _absolute(inp.path))
            if relation:
                raise OutputError(
                    f"output {out.flag} {out.path} {relation} input {inp.flag} "
                    f"{inp.path}; write the output elsewhere"
                )
    for out in outputs:
        _check_existing(command, out, flags)


def _check_existing(command: str, out: Output, flags: dict[str, Any]) -> None:
    path, kind = out.path, out.kind
    for parent in _absolute(path).parents:
        if parent.exists():
            if not parent.is_dir():
                raise OutputError(
                    f"output {out.flag} {path}: {parent} is {what_is(parent)}, not a directory"
                )
            break
    if not path.exists() and not path.is_symlink():
        return
    if path.is_dir() != kind.directory:
        raise OutputError(
            f"output {out.flag} {path} is {what_is(path)}; {command} writes "
            f"{kind.a_noun} there; remove it or choose another path"
        )
    if _safe(kind, path):
        if kind.reuse_flag and not flags.get(kind.reuse_flag):
            raise OutputError(
                f"output {out.flag} {path} already holds {kind.a_noun}; pass "
                f"--{kind.reuse_flag.replace('_', '-')} to continue it or choose another path"
            )
        return
    # Nothing to lose: an empty file, or folders holding no file (what a run that failed
    # early, e.g. on a full disk, leaves), are taken over.
    if path.is_dir():
        empty = not any(not p.is_dir() or p.is_symlink() for p in path.rglob("*"))
    else:
        empty = path.stat().st_size == 0
    if empty:
        return
    raise OutputError(
        f"output {out.flag} {path} is {what_is(path)}, not {kind.a_noun} made by "
        f"slamperf; refusing to replace it (remove it or choose another path)"
    )


SCHEMES = ("sqlite", "postgresql", "mysql", "mssql", "http", "https", "databricks", "file")


def store_path(flag: str, uri: str) -> Path | None:
    """The SQLite file of a tracking URI (a bare ``.db`` path counts as one), else None.

    Raises TrackingError for a scheme MLflow cannot open (``foo://bar``), so that no command
    gets as far as MLflow's own multi-line error.
    """
    if "://" not in uri:
        return Path(uri)
    scheme = uri.split(":", 1)[0].split("+", 1)[0].lower()
    if scheme not in SCHEMES:
        raise TrackingError(
            f"{flag} {uri}: unknown tracking URI scheme {scheme!r}; expected one of "
            f"{', '.join(SCHEMES)}"
        )
    if scheme == "sqlite":
        return Path(uri.removeprefix(uri.split(":///", 1)[0] + ":///"))
    return None


def check_store(flag: str, uri: str, *, creates: bool) -> None:
    """A SQLite store must be MLflow's; a command that only reads one never creates it."""
    path = store_path(flag, uri)
    if path is None:
        return
    if not path.exists():
        if not creates:
            raise TrackingError(
                f"{flag} {uri}: no MLflow store at {path} (create it with "
                "`slamperf mlflow init`, or give the store the runs were logged to)"
            )
        return
    if not is_mlflow_sqlite(path):
        raise TrackingError(f"{flag} {uri}: {path} is {what_is(path)}, not an MLflow SQLite store")
