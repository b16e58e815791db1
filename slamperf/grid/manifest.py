"""The grid manifest: one row per configuration, read by array tasks by their index.

Layout next to the manifest file ``DIR/manifest.csv`` (or ``.parquet``)::

    DIR/configs/<id>.yaml     resolved config of each row (what the task trains)
    DIR/.manifest.csv.rows    where each record of a CSV manifest starts (one task, one seek)

Columns: ``index`` (the SLURM array task id), ``id`` (config hash), ``hypothesis``,
``config`` and ``run_dir`` (paths relative to the manifest's folder, so a manifest stays
valid when the project folder is moved or mounted elsewhere on a compute node), then one
``set.<dotted key>`` column per overridden key with its value as JSON (exact for numbers
and lists, comparable across rows) and one ``tag.<name>`` column per hypothesis tag.
"""

from __future__ import annotations

import csv
import io
import json
import os
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Any, cast

import pandas as pd

from slamperf.atomic import atomic_path, write_text
from slamperf.config import dump_yaml, read_yaml
from slamperf.errors import WorkflowError
from slamperf.grid.expand import GridPoint

RESULT_FILE = "result.json"
REQUIRED_COLUMNS = ("index", "id", "hypothesis", "config", "run_dir")


class ManifestFormat(Enum):
    """File formats a manifest can be written in, chosen by suffix."""

    CSV = ".csv"
    PARQUET = ".parquet"

    @classmethod
    def of(cls, path: Path) -> ManifestFormat:
        try:
            return cls(path.suffix.lower())
        except ValueError:
            raise WorkflowError(
                f"{path}: manifest must end in .csv or .parquet, got {path.suffix!r}"
            ) from None


@dataclass(frozen=True)
class ManifestRow:
    """One configuration with absolute paths resolved against the manifest's folder."""

    index: int
    id: str
    hypothesis: str
    config_path: Path
    run_dir: Path
    overrides: dict[str, Any]
    tags: dict[str, str]

    @property
    def result_path(self) -> Path:
        """Written last by training: its presence means the configuration is finished."""
        return self.run_dir / RESULT_FILE

    def load_config(self) -> dict[str, Any]:
        """The resolved config this row trains."""
        return read_yaml(self.config_path)


def _rel(path: Path, start: Path) -> str:
    return os.path.relpath(path.resolve(), start.resolve())


def write_manifest(points: Sequence[GridPoint], out: str | Path, runs_dir: str | Path) -> Path:
    """Write the resolved configs, then the manifest (last, atomically); return its path.

    ``runs_dir`` is where each row's training run goes (``runs_dir/<id>/``).
    """
    out = Path(out)
    fmt = ManifestFormat.of(out)
    folder = out.parent
    folder.mkdir(parents=True, exist_ok=True)
    runs_dir = Path(runs_dir)
    records = []
    sections: dict[str, str] = {}
    for point in points:
        config_path = folder / "configs" / f"{point.id}.yaml"
        write_text(config_path, _config_text(point.config, sections))
        record: dict[str, Any] = {
            "index": point.index,
            "id": point.id,
            "hypothesis": point.hypothesis,
            "config": _rel(config_path, folder),
            "run_dir": _rel(runs_dir / point.id, folder),
        }
        for key, value in point.overrides.items():
            record[f"set.{key}"] = json.dumps(value)
        for key, value in point.tags.items():
            record[f"tag.{key}"] = value
        records.append(record)
    frame = pd.DataFrame.from_records(records, columns=_columns(records))
    with atomic_path(out) as tmp:
        if fmt is ManifestFormat.CSV:
            frame.to_csv(tmp, index=False)
            _write_offsets(tmp, _offsets_path(out))
        else:
            frame.to_parquet(tmp, index=False)
    return out


def _offsets_path(manifest: Path) -> Path:
    """``DIR/.manifest.csv.rows`` beside a CSV manifest: where each of its records starts."""
    return manifest.with_name(f".{manifest.name}.rows")


_OFFSET = struct.Struct("<q")


def _write_offsets(table: Path, out: Path) -> None:
    """Byte offsets of the CSV ``table``'s records: its size, then the start of the header, of each row,
    and the end, 8 bytes each (little-endian), so one array task reads its row with one seek.

    A record ends at a line end outside quotes (CSV doubles a quote inside a quoted field,
    so an odd count of quotes on a line toggles "inside"); written before the manifest
    itself, which stays the last file of :func:`write_manifest`.
    """
    data = table.read_bytes()
    starts, inside, at = [0], False, 0
    for line in data.splitlines(keepends=True):
        at += len(line)
        inside ^= line.count(b'"') % 2 == 1
        if not inside:
            starts.append(at)
    if starts[-1] != len(data):
        starts.append(len(data))
    with atomic_path(out) as tmp:
        tmp.write_bytes(b"".join(_OFFSET.pack(v) for v in [len(data), *starts]))


def _config_text(config: Mapping[str, Any], sections: dict[str, str]) -> str:
    """:func:`~slamperf.config.dump_yaml` of ``config``, one top-level section at a time.

    A block mapping's text is its items' texts one after another, so each distinct section
    is written out once per grid (``sections``: its ``repr`` -> its YAML; ``repr`` keeps
    key order and tells ``1``, ``1.0``, ``True`` and ``"1"`` apart, as YAML does): the
    points of a grid share most sections, and representing every value of every point's
    config was most of writing a 1,000-point manifest.
    """
    if not config:
        return dump_yaml(config)
    parts = []
    for name, value in config.items():
        key = repr((name, value))
        if key not in sections:
            sections[key] = dump_yaml({name: value})
        parts.append(sections[key])
    return "".join(parts)


def _columns(records: list[dict[str, Any]]) -> list[str]:
    extra: list[str] = []
    for record in records:
        extra.extend(k for k in record if k not in REQUIRED_COLUMNS and k not in extra)
    return [*REQUIRED_COLUMNS, *extra]


@dataclass(frozen=True)
class Manifest:
    """A loaded manifest: rows by array index."""

    path: Path
    rows: tuple[ManifestRow, ...]

    def row(self, index: int) -> ManifestRow:
        """The row of SLURM array task ``index``."""
        if not 0 <= index < len(self.rows):
            raise WorkflowError(
                f"{self.path}: no row with index {index} (manifest has {len(self.rows)} rows)"
            )
        return self.rows[index]

    def by_id(self, point_id: str) -> ManifestRow:
        """The row with config hash ``point_id``."""
        for row in self.rows:
            if row.id == point_id:
                return row
        raise WorkflowError(f"{self.path}: no row with id {point_id!r}")

    def missing(self) -> list[ManifestRow]:
        """Rows whose training has not written its result file yet."""
        return [row for row in self.rows if not row.result_path.is_file()]


def _frame(path: Path) -> pd.DataFrame:
    """The manifest's cells as text, its required columns checked.

    Its column names and cells are str (pandas types a record as Hashable -> Any).
    """
    fmt = ManifestFormat.of(path)
    if not path.is_file():
        raise WorkflowError(f"{path}: manifest not found")
    if fmt is ManifestFormat.CSV:
        frame = pd.read_csv(path, dtype=str, keep_default_na=False)
    else:
        frame = pd.read_parquet(path).fillna("").astype(str)
    absent = [c for c in REQUIRED_COLUMNS if c not in frame.columns]
    if absent:
        raise WorkflowError(f"{path}: missing column(s) {absent}; expected {REQUIRED_COLUMNS}")
    return frame


def _row(folder: Path, rec: dict[str, str], index: int) -> ManifestRow:
    overrides = {k[4:]: json.loads(v) for k, v in rec.items() if k.startswith("set.") and v}
    tags = {k[4:]: v for k, v in rec.items() if k.startswith("tag.") and v}
    return ManifestRow(
        index=index,
        id=rec["id"],
        hypothesis=rec["hypothesis"],
        config_path=(folder / rec["config"]).resolve(),
        run_dir=(folder / rec["run_dir"]).resolve(),
        overrides=overrides,
        tags=tags,
    )


def read_manifest(path: str | Path) -> Manifest:
    """Load and check a manifest written by :func:`write_manifest`."""
    path = Path(path)
    frame = _frame(path)
    rows: list[ManifestRow] = []
    records = cast(list[dict[str, str]], frame.to_dict("records"))  # text, see _frame
    for line, rec in enumerate(records, start=2):
        try:
            index = int(rec["index"])
        except ValueError:
            raise WorkflowError(
                f"{path}:{line}: index {rec['index']!r} is not an integer"
            ) from None
        if index != len(rows):
            raise WorkflowError(f"{path}:{line}: index {index}, expected {len(rows)}")
        rows.append(_row(path.parent, rec, index))
    return Manifest(path, tuple(rows))


def read_manifest_row(path: str | Path, index: int) -> ManifestRow:
    """Row ``index`` alone, as one array task needs it.

    Every task of an N-point grid reads the manifest, so building all N rows (two path
    resolutions and the JSON of every override per row) in each task made the grid's total
    reading cost grow as N²; this builds one row, and of a CSV manifest that
    :func:`write_manifest` wrote reads only the header and that row (:func:`_offset_row`);
    anything else is parsed whole. A manifest whose index column is not 0..N-1 gets
    :func:`read_manifest`'s message naming the line.
    """
    path = Path(path)
    found = _offset_row(path, index)
    if found is not None:
        return _row(path.parent, found, index)
    frame = _frame(path)
    if frame["index"].tolist() != [str(i) for i in range(len(frame))]:
        read_manifest(path)  # raises, naming the first bad line
    if not 0 <= index < len(frame):
        raise WorkflowError(f"{path}: no row with index {index} (manifest has {len(frame)} rows)")
    return _row(path.parent, cast(dict[str, str], frame.iloc[index].to_dict()), index)


def _offset_row(path: Path, index: int) -> dict[str, str] | None:
    """Row ``index`` of a CSV manifest through its offsets file: the header and one record
    read, whatever the number of rows (parsing the whole file per task made a 5,000-point
    grid spend 20 ms a task, ~N² over the grid).

    ``None`` (read the whole file instead) unless the offsets fit this very file (its size),
    ``index`` is one of its rows, and the record read has the header's columns and that
    index: a manifest edited or written by other means is read as before.
    """
    if ManifestFormat.of(path) is not ManifestFormat.CSV or index < 0:
        return None
    width = _OFFSET.size
    try:
        with _offsets_path(path).open("rb") as f:
            size, head, first = (_OFFSET.unpack(f.read(width))[0] for _ in range(3))
            f.seek(width * (index + 2))  # entries: size, header start, row 0 start, ..., end
            start, end = (_OFFSET.unpack(f.read(width))[0] for _ in range(2))
        if size != path.stat().st_size or not head <= first <= start <= end <= size:
            return None
        with path.open("rb") as f:
            f.seek(head)
            header_text = f.read(first - head).decode()
            f.seek(start)
            row_text = f.read(end - start).decode()
    except (OSError, struct.error, UnicodeDecodeError):
        return None
    try:
        header = next(csv.reader(io.StringIO(header_text)))
        records = list(csv.reader(io.StringIO(row_text)))
    except (csv.Error, StopIteration):
        return None
    if len(records) != 1 or len(records[0]) != len(header):
        return None
    record = dict(zip(header, records[0], strict=True))
    if any(c not in record for c in REQUIRED_COLUMNS) or record["index"] != str(index):
        return None
    return record
    return None
