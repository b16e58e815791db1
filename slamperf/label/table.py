"""The dataset table: one row per labelled frame, with sensor paths, raw errors, classes, split.

``build_table`` turns a sequences root and one SLAM run per sequence into
``TABLE.parquet`` (or ``.csv``) with columns ``sequence, frame, timestamp, image_0, image_1,
velodyne, rpe_t, rpe_r, class_t, class_r, split`` (loso adds per-fold class columns, see
:mod:`.labelset`) and a sidecar ``TABLE.json`` with class edges, class counts per part,
leakage report, per-run devkit segment errors and provenance (SHA-256 of every trajectory,
status and ground-truth file, each run's ``run.json``, the config and its hash).
``resplit_table`` re-splits an existing table under another config. With
``labels.aggregate: median`` a sequence may have several runs (its ``slam.repeats``); its
rows are then the per-frame medians of :func:`median_rows`, and its sidecar entry lists every
repeat's provenance under ``repeats``.

Paths are absolute; a sensor folder that a sequence does not have gives null paths. Both
files are written under temporary names and renamed only after everything succeeded.
"""

from __future__ import annotations

import datetime as dt
import enum
import hashlib
import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from tqdm import tqdm

from slamperf import __version__, kitti
from slamperf.atomic import atomic_path
from slamperf.config import config_hash
from slamperf.errors import DatasetError, KittiFormatError, LabelError, SlamError
from slamperf.label.labelset import COMPONENTS, Aggregate, LabelConfig, apply_labels
from slamperf.label.rpe import label_run, load_run
from slamperf.label.segments import segment_errors
from slamperf.slam.contract import read_run_info

BASE_COLUMNS = (
    "sequence",
    "frame",
    "timestamp",
    "image_0",
    "image_1",
    "velodyne",
    "rpe_t",
    "rpe_r",
)
#: What every table has, and what its readers (training, cache, evaluation) rely on.
COLUMNS: tuple[str, ...] = (*BASE_COLUMNS, *(cls for _, cls in COMPONENTS), "split")
RUN_FILES = ("trajectory.txt", "status.csv", "run.json")
#: status.csv timestamps must agree with times.txt to this many seconds (KITTI: 0.1 s frames).
TIME_TOL_S = 1e-3
SIDECAR_VERSION = 1


class TableFormat(enum.Enum):
    """File format of the dataset table (the sidecar is always JSON)."""

    PARQUET = "parquet"
    CSV = "csv"

    @classmethod
    def for_path(cls, path: Path) -> TableFormat:
        """Format from the file suffix (``.parquet`` or ``.csv``)."""
        for fmt in cls:
            if path.suffix == f".{fmt.value}":
                return fmt
        raise LabelError(f"{path}: table file must end in .parquet or .csv")


@dataclass(frozen=True)
class RunInput:
    """One SLAM run directory (trajectory.txt, status.csv, run.json) of one sequence."""

    sequence: str
    path: Path


def sidecar_path(table_path: Path) -> Path:
    """``TABLE.parquet`` → ``TABLE.json``."""
    return table_path.with_suffix(".json")


def sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def _read_run_info(path: Path) -> dict[str, Any]:
    """The run's ``run.json``, its error re-raised as a labelling input's."""
    try:
        return read_run_info(path)
    except SlamError as err:
        raise LabelError(str(err)) from err


def label_sequence(root: Path, run: RunInput, cfg: LabelConfig) -> tuple[pd.DataFrame, dict]:
    """Rows and sidecar run entry of one sequence (errors name the sequence and file)."""
    seq_dir = root / "sequences" / run.sequence
    gt_path = root / "poses" / f"{run.sequence}.txt"
    if not gt_path.is_file():
        raise LabelError(f"sequence {run.sequence}: no ground truth {gt_path}")
    for name in RUN_FILES:
        if not (run.path / name).is_file():
            raise LabelError(f"sequence {run.sequence}: run directory {run.path} has no {name}")
    try:
        seq = kitti.open_sequence(seq_dir)
    except KittiFormatError as err:
        raise LabelError(f"sequence {run.sequence}: {err}") from err
    traj, status_path = run.path / "trajectory.txt", run.path / "status.csv"
    aligned = load_run(gt_path, traj, status_path)
    errors = label_run(aligned, delta=cfg.delta, anchor=cfg.anchor)
    status = aligned.status
    assert status is not None  # load_run was given the status file
    off = np.flatnonzero(np.abs(status.timestamps - seq.times) > TIME_TOL_S)
    if len(off):
        i = int(off[0])
        raise LabelError(
            f"{status_path}:{i + 2}: timestamp {float(status.timestamps[i])!r} of frame {i} does not "
            f"match {seq_dir / 'times.txt'} ({float(seq.times[i])!r}, tolerance {TIME_TOL_S} s)"
        )
    f = errors.frames

    def paths(files: tuple[Path, ...]) -> list[str | None]:
        if not files:
            return [None] * len(f)
        return [str(files[i].resolve()) for i in f]

    rows = pd.DataFrame(
        {
            "sequence": run.sequence,
            "frame": f,
            "timestamp": seq.times[f],
            "image_0": paths(seq.image_0),
            "image_1": paths(seq.image_1),
            "velodyne": paths(seq.velodyne),
            "rpe_t": errors.rpe_t,
            "rpe_r": errors.rpe_r,
        }
    )
    entry = {
        "run_dir": str(run.path.resolve()),
        "frames": len(seq),
        "labelled": len(f),
        "summary": errors.summary(),
        "segments": segment_errors(
            aligned.gt_poses, aligned.dense_estimate(), aligned.has_estimate()
        ).as_dict(),
        "sha256": {
            "trajectory.txt": sha256(traj),
            "status.csv": sha256(status_path),
            "ground_truth": sha256(gt_path),
        },
        "run_json": _read_run_info(run.path / "run.json"),
        "sensors": [s for s in ("image_0", "image_1", "velodyne") if getattr(seq, s)],
    }
    return rows, entry


def group_repeats(runs: Sequence[RunInput]) -> dict[str, list[RunInput]]:
    """Runs by sequence, in the order given (a sequence's first run is its first repeat)."""
    repeats: dict[str, list[RunInput]] = {}
    for run in runs:
        repeats.setdefault(run.sequence, []).append(run)
    return repeats


def median_rows(repeats: list[pd.DataFrame]) -> pd.DataFrame:
    """One sequence's rows from its repeats (``labels.aggregate: median``), in frame order.

    A frame is labelled when more than half of the repeats labelled it (a repeat that lost
    the frame, or re-initialised inside its pair, gives it no value, never a zero); its
    ``rpe_t`` and ``rpe_r`` are the medians over those repeats (numpy's median: the mean of
    the middle two for an even count). Sensor paths and timestamps are the sequence's, the
    same in every repeat.
    """
    stacked = pd.concat(repeats, ignore_index=True).drop_duplicates("frame")
    rows = stacked.sort_values("frame", kind="stable").reset_index(drop=True)
    frames = rows["frame"].to_numpy(np.int64)
    values = np.full((2, len(repeats), len(frames)), np.nan)  # component x repeat x frame
    for k, repeat in enumerate(repeats):
        at = np.searchsorted(frames, repeat["frame"].to_numpy(np.int64))
        values[:, k, at] = repeat[["rpe_t", "rpe_r"]].to_numpy(np.float64).T
    keep = np.isfinite(values[0]).sum(axis=0) * 2 > len(repeats)
    rows = rows[keep].reset_index(drop=True)
    medians = np.nanmedian(values[:, :, keep], axis=1)
    rows["rpe_t"], rows["rpe_r"] = medians[0], medians[1]
    return rows[list(BASE_COLUMNS)]


def json_ready(value: Any) -> Any:
    """NaN/inf (a summary of nothing) → null, so the sidecar (and noise report) is strict JSON."""
    if isinstance(value, float) and not np.isfinite(value):
        return None
    if isinstance(value, Mapping):
        return {k: json_ready(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_ready(v) for v in value]
    return value


def write_table(table: pd.DataFrame, sidecar: dict[str, Any], out: Path) -> Path:
    """Write the table and its sidecar atomically (both renamed only when both are written)."""
    fmt = TableFormat.for_path(out)
    text = json.dumps(sidecar, indent=2, sort_keys=True, allow_nan=False) + "\n"
    with atomic_path(out) as tmp_table, atomic_path(sidecar_path(out)) as tmp_side:
        if fmt is TableFormat.PARQUET:
            table.to_parquet(tmp_table, index=False)
        else:
            table.to_csv(tmp_table, index=False)
        tmp_side.write_text(text)
    return out


#: what each source column holds, for messages
SENSORS = {"image_0": "camera images", "image_1": "camera images", "velodyne": "velodyne scans"}


def require_sensor(table: pd.DataFrame, path: Path, columns: Sequence[str], use: str) -> None:
    """Refuse, naming the sequence, rows without a file in each of ``columns`` (a lidar-only
    sequence has no images, a camera-only KITTI download no ``velodyne``: they are separate
    downloads). ``use``: what needs them, for the message."""
    for column in columns:
        missing = table[column].isna() | (table[column].astype(str) == "")
        if missing.any():
            seqs = sorted(set(table.loc[missing, "sequence"]))
            raise DatasetError(
                f"{path}: sequence(s) {', '.join(seqs)} have no {column} ({int(missing.sum())} "
                f"rows): their labels come from a sequence without {SENSORS[column]}, and "
                f"{use} needs {' and '.join(columns)}; label a sequence with "
                f"{' and '.join(columns)} for it"
            )


def require_stereo(table: pd.DataFrame, path: Path, use: str) -> None:
    """:func:`require_sensor` for both camera images."""
    require_sensor(table, path, ("image_0", "image_1"), use)


def read_rows(path: str | os.PathLike[str]) -> pd.DataFrame:
    """The table's rows (the one parser of the file); ``sequence`` is str.

    ``split`` keeps its stored type: names (str), or fold numbers (int) of a loso table.
    Checks that every column in :data:`COLUMNS` is there; the sidecar is not needed (see
    :func:`read_table` and :func:`read_sidecar`).
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: label table not found")
    try:
        if path.suffix == ".parquet":
            table = pd.read_parquet(path)
        elif path.suffix == ".csv":
            table = pd.read_csv(path, dtype={"sequence": str})
        else:
            raise DatasetError(f"{path}: expected a .parquet or .csv label table")
    except (OSError, ValueError) as err:
        raise DatasetError(f"{path}: cannot read label table: {err}") from err
    missing = [c for c in COLUMNS if c not in table.columns]
    if missing:
        raise DatasetError(
            f"{path}: missing column(s) {missing}; a label table has columns {list(COLUMNS)}"
        )
    table = table.reset_index(drop=True)
    table["sequence"] = table["sequence"].astype(str)
    return table


def read_sidecar(table_path: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The table's sidecar JSON (``TABLE.json``), or None when the table has none."""
    side = sidecar_path(Path(table_path))
    if not side.is_file():
        return None
    try:
        meta = json.loads(side.read_text())
    except (OSError, ValueError) as err:
        raise DatasetError(f"{side}: unreadable label sidecar: {err}") from err
    if not isinstance(meta, dict):
        raise DatasetError(f"{side}: label sidecar must hold a JSON object")
    return meta


def read_table(path: str | os.PathLike[str]) -> tuple[pd.DataFrame, dict[str, Any]]:
    """Read a table and its sidecar; refuse a table without its sidecar."""
    path = Path(path)
    TableFormat.for_path(path)
    meta = read_sidecar(path)
    if meta is None:
        raise LabelError(f"{path}: its sidecar {sidecar_path(path).name} does not exist")
    return read_rows(path), meta


def _sidecar(
    table_path: Path, cfg: LabelConfig, split_meta: dict, extra: Mapping[str, Any]
) -> dict[str, Any]:
    config = cfg.as_dict()
    sidecar = {
        "version": SIDECAR_VERSION,
        "table": table_path.name,
        "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "slamperf_version": __version__,
        "config": config,
        "config_hash": config_hash(config),
        "split": split_meta,
        **extra,
    }
    return json_ready(sidecar)


def build_table(
    root: str | os.PathLike[str],
    runs: list[RunInput],
    cfg: LabelConfig,
    out: str | os.PathLike[str],
) -> tuple[pd.DataFrame, dict[str, Any]]:
    """Label every run, split, classify and write ``out`` + sidecar; return both."""
    root, out = Path(root), Path(out)
    TableFormat.for_path(out)
    if not runs:
        raise LabelError("label build: no SLAM runs given")
    repeats = group_repeats(runs)
    dupes = sorted(s for s, given in repeats.items() if len(given) > 1)
    if dupes and cfg.aggregate is Aggregate.FIRST:
        raise LabelError(
            f"label build: more than one run for sequence(s) {', '.join(dupes)}; labels.aggregate "
            "is 'first' (one run per sequence): give the first repeat only, or set "
            "labels.aggregate: median"
        )
    parts, entries = [], {}
    for seq, given in tqdm(repeats.items(), desc="label", unit="seq", disable=None):
        labelled = [label_sequence(root, run, cfg) for run in given]
        rows, entries[seq] = labelled[0]
        if len(given) > 1:
            rows = median_rows([r for r, _ in labelled])
            entries[seq] = {
                **entries[seq],
                "labelled": len(rows),
                "repeats": [entry for _, entry in labelled],
            }
        parts.append(rows)
    table, split_meta = apply_labels(pd.concat(parts, ignore_index=True), cfg)
    sidecar = _sidecar(out, cfg, split_meta, {"root": str(root.resolve()), "runs": entries})
    write_table(table, sidecar, out)
    return table, sidecar


def resplit_table(
    table_path: str | os.PathLike[str], cfg: LabelConfig, out: str | os.PathLike[str]
) -> tuple[pd.DataFrame, dict[str, Any]]:
    """Re-split an existing table: new split, classes from the new training part, new sidecar.

    The raw errors are reused, so ``delta`` and ``anchor`` must be those the table was made
    with.
    """
    table_path, out = Path(table_path), Path(out)
    TableFormat.for_path(out)
    table, old = read_table(table_path)
    made = old.get("config", {})
    for key, value in (("delta", cfg.delta), ("anchor", cfg.anchor.value)):
        if made.get(key) != value:
            raise LabelError(
                f"{table_path}: made with labels.{key} = {made.get(key)!r}, config asks "
                f"{value!r}; re-splitting cannot change it (rebuild the table)"
            )
    table, split_meta = apply_labels(table[list(BASE_COLUMNS)], cfg)
    extra = {
        "root": old.get("root"),
        "runs": old.get("runs", {}),
        "resplit_from": {"table": str(table_path.resolve()), "sha256": sha256(table_path)},
    }
    sidecar = _sidecar(out, cfg, split_meta, extra)
    write_table(table, sidecar, out)
    return table, sidecar
