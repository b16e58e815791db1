"""Preprocessing cache: each frame's input decoded once (stereo pair or lidar scan), memory-mapped.

Decoding two PNGs and resizing them, or reading and projecting a scan, costs milliseconds
per frame, repeated every epoch of every run of a grid; the cache pays it once. Two inputs
(:class:`CacheInput`), one folder per sequence of the table::

    DIR/<sequence>/manifest.json          what was built, from what, with which parameters
    DIR/<sequence>/pairs-<digest>.npy     stereo (:class:`PreprocessParams`): (N, 2, H, W) uint8;
                                          row i = manifest["frames"][i], channel 0 = image_0
                                          (left), 1 = image_1 (right)
    DIR/<sequence>/scans-<digest>.npy     lidar (:class:`LidarParams`): (N, 3, rows, cols)
                                          float32 range images (range, intensity, valid) of
                                          the ``velodyne`` scans, see :mod:`.range_image`

The manifest keys every row by its source files' path, size and mtime (ns) and holds the
preprocessing parameters. Rebuilding copies rows whose sources are
unchanged from the previous array and decodes only the others; a change of parameters
decodes everything. Interruption safety: the new array is written under a temporary name,
renamed to a name no manifest refers to yet, and only then is the manifest replaced
(atomically), so a reader sees either the old complete cache or the new complete one.
Reading checks the parameters, the array's size on disk (a truncated file is refused) and,
by default, that no source file changed since it was cached.
"""

from __future__ import annotations

import enum
import hashlib
import json
import logging
import os
from collections.abc import Iterable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np
import pandas as pd
from tqdm import tqdm

from slamperf.atomic import atomic_path, write_text
from slamperf.cache.range_image import RangeImageParams, project_scan
from slamperf.errors import DatasetError
from slamperf.label.table import read_rows, require_sensor

log = logging.getLogger(__name__)

CACHE_FORMAT = 1
MANIFEST = "manifest.json"
_HEADER_READERS = {
    (1, 0): np.lib.format.read_array_header_1_0,
    (2, 0): np.lib.format.read_array_header_2_0,
}


class Interpolation(enum.StrEnum):
    """Resize filter. ``area`` is what :func:`slamperf.train.data.load_pair` uses."""

    AREA = "area"
    LINEAR = "linear"

    @property
    def cv2_flag(self) -> int:
        return {"area": cv2.INTER_AREA, "linear": cv2.INTER_LINEAR}[self.value]


class CacheInput(Protocol):
    """One kind of cached input: its source columns, the parameters it is keyed by, a decoder.

    A cache is valid only for equal :meth:`as_dict`; rows are :meth:`shape` arrays of
    :attr:`dtype`, decoded from the table's :attr:`columns` of one row.
    """

    @property
    def columns(self) -> tuple[str, ...]:
        """Label-table columns naming one row's source files, in the order decoded."""
        ...

    @property
    def name(self) -> str:
        """The input's name (``stereo``, ``lidar``), for messages."""
        ...

    @property
    def prefix(self) -> str:
        """Array file name prefix (``pairs``, ``scans``)."""
        ...

    @property
    def dtype(self) -> type[np.generic]: ...

    def shape(self) -> tuple[int, ...]:
        """One row's array shape."""
        ...

    def as_dict(self) -> dict[str, Any]: ...

    def decode(self, paths: Sequence[str]) -> np.ndarray:
        """The row's array from its source files (``columns`` order)."""
        ...

    def rebuild(self) -> str:
        """The command that builds a cache of these parameters, for messages."""
        ...


@dataclass(frozen=True)
class PreprocessParams:
    """Everything that decides the cached pixels of a stereo pair."""

    size: tuple[int, int]  # (height, width) in pixels after resizing
    interpolation: Interpolation = Interpolation.AREA

    def as_dict(self) -> dict[str, Any]:
        return {
            "format": CACHE_FORMAT,
            "size": [int(self.size[0]), int(self.size[1])],
            "interpolation": self.interpolation.value,
            "colour": "grey",
        }

    name = "stereo"
    columns = ("image_0", "image_1")
    prefix = "pairs"
    dtype = np.uint8

    def shape(self) -> tuple[int, ...]:
        return (2, *self.size)

    def decode(self, paths: Sequence[str]) -> np.ndarray:
        return decode_pair(paths[0], paths[1], self)

    def rebuild(self) -> str:
        return f"slamperf cache build --size {self.size[0]}x{self.size[1]}"


@dataclass(frozen=True)
class LidarParams:
    """A lidar cache's parameters: the range-image projection of each ``velodyne`` scan."""

    projection: RangeImageParams

    def as_dict(self) -> dict[str, Any]:
        return {"format": CACHE_FORMAT, "input": "lidar", **self.projection.as_dict()}

    name = "lidar"
    columns = ("velodyne",)
    prefix = "scans"
    dtype = np.float32

    def shape(self) -> tuple[int, ...]:
        return (len(self.projection.as_dict()["channels"]), *self.projection.size)

    def decode(self, paths: Sequence[str]) -> np.ndarray:
        return project_scan(paths[0], self.projection)

    def rebuild(self) -> str:
        rows, cols = self.projection.size
        return f"slamperf cache build --input lidar --size {rows}x{cols}"


def parse_size(text: str) -> tuple[int, int]:
    """``"128x416"`` -> (128, 416) = (height, width)."""
    try:
        height, width = (int(v) for v in text.lower().split("x"))
    except ValueError as err:
        raise DatasetError(f"size {text!r}: expected HEIGHTxWIDTH, e.g. 128x416") from err
    if height < 1 or width < 1:
        raise DatasetError(f"size {text!r}: height and width must be positive")
    return height, width


def decode_pair(left: str, right: str, params: PreprocessParams) -> np.ndarray:
    """Read both grey PNGs and resize them -> (2, H, W) uint8 (left, right).

    The two images of a stereo pair must have the same size: resizing unequal images to one
    size would silently distort one of them.
    """
    images = []
    for path in (left, right):
        img = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise DatasetError(f"{path}: cannot decode image")
        images.append(img)
    if images[0].shape != images[1].shape:
        raise DatasetError(
            f"{left} is {images[0].shape[1]}x{images[0].shape[0]} but {right} is "
            f"{images[1].shape[1]}x{images[1].shape[0]}: a stereo pair needs equal sizes"
        )
    height, width = params.size
    out = np.empty((2, height, width), np.uint8)
    for i, img in enumerate(images):
        out[i] = cv2.resize(img, (width, height), interpolation=params.interpolation.cv2_flag)
    return out


@dataclass(frozen=True)
class FrameSource:
    """One table row's source files (stereo: image_0, image_1; lidar: velodyne)."""

    frame: int
    paths: tuple[str, ...]

    def key(self) -> list[Any]:
        """[path, size, mtime_ns] per file, flat: changes when any of the files changes."""
        out: list[Any] = []
        for path in self.paths:
            try:
                st = os.stat(path)
            except OSError as err:
                raise DatasetError(
                    f"{path}: source of frame {self.frame} not readable: {err}"
                ) from err
            out += [path, st.st_size, st.st_mtime_ns]
        return out

    @classmethod
    def from_key(cls, frame: int, key: Sequence[Any]) -> FrameSource:
        return cls(frame, tuple(key[0::3]))


def table_sources(
    table: pd.DataFrame, where: str, columns: Sequence[str] = PreprocessParams.columns
) -> dict[str, list[FrameSource]]:
    """Sequence -> its frames' sources in frame order; one source per (sequence, frame)."""
    out: dict[str, dict[int, FrameSource]] = {}
    named = zip(*(table[c] for c in columns), strict=True)
    for row, (seq, frame, paths) in enumerate(
        zip(table["sequence"], table["frame"], named, strict=True)
    ):
        src = FrameSource(int(frame), tuple(str(p) for p in paths))
        seen = out.setdefault(str(seq), {}).setdefault(src.frame, src)
        if seen != src:
            raise DatasetError(
                f"{where}: row {row}: sequence {seq} frame {frame} has {'/'.join(columns)} "
                f"{src.paths} but an earlier row has {seen.paths}; one frame, one source"
            )
    return {seq: [frames[k] for k in sorted(frames)] for seq, frames in sorted(out.items())}


@dataclass(frozen=True)
class SequenceCache:
    """One sequence's cached rows; ``pairs`` is a read-only memory map (N, *params.shape()):
    stereo pairs or range images."""

    sequence: str
    params: CacheInput
    frames: np.ndarray  # (N,) int64
    sources: list[list[Any]]  # per row, FrameSource.key() at build time
    pairs: np.ndarray
    array_path: Path


def _read_manifest(seq_dir: Path) -> dict[str, Any]:
    path = seq_dir / MANIFEST
    if not path.is_file():
        raise DatasetError(f"{path}: no cache manifest; build it with `slamperf cache build`")
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise DatasetError(f"{path}: unreadable cache manifest: {err}") from err
    for key in ("params", "array", "shape", "frames", "sources"):
        if key not in manifest:
            raise DatasetError(f"{path}: cache manifest lacks field {key!r}; rebuild the cache")
    return manifest


def _open_array(path: Path, shape: Sequence[int], want_dtype: type[np.generic]) -> np.ndarray:
    """Memory-map a cached .npy after checking its header and its full length on disk."""
    expected = tuple(int(s) for s in shape)
    kind = np.dtype(want_dtype)
    try:
        with path.open("rb") as f:
            version = np.lib.format.read_magic(f)
            if version not in _HEADER_READERS:
                raise ValueError(f"npy format version {version} not written by this cache")
            header = _HEADER_READERS[version](f)
            offset = f.tell()
    except (OSError, ValueError) as err:
        raise DatasetError(f"{path}: unreadable cache array ({err}); rebuild the cache") from err
    file_shape, _, dtype = header
    if tuple(file_shape) != expected or dtype != kind:
        raise DatasetError(
            f"{path}: holds {dtype} {tuple(file_shape)}, the manifest says {kind} {expected}; "
            "rebuild the cache"
        )
    want = offset + int(np.prod(expected)) * kind.itemsize
    have = path.stat().st_size
    if have != want:
        raise DatasetError(
            f"{path}: {have} bytes on disk, {want} expected for {expected} {kind} "
            "(truncated or damaged); rebuild the cache"
        )
    return np.load(path, mmap_mode="r")


def open_sequence_cache(
    cache_dir: Path, sequence: str, params: CacheInput, check_sources: bool = True
) -> SequenceCache:
    """Open ``cache_dir/sequence`` for ``params``; DatasetError if it is absent, other, or stale."""
    seq_dir = Path(cache_dir) / sequence
    manifest = _read_manifest(seq_dir)
    where = seq_dir / MANIFEST
    want = params.as_dict()
    for field, value in want.items():
        if manifest["params"].get(field) != value:
            raise DatasetError(
                f"{where}: cache built with {field}={manifest['params'].get(field)!r}, "
                f"{value!r} wanted; rebuild with `{params.rebuild()}`"
            )
    pairs = _open_array(seq_dir / manifest["array"], manifest["shape"], params.dtype)
    sources = manifest["sources"]
    frames = np.asarray(manifest["frames"], dtype=np.int64)
    if not len(frames) == len(sources) == pairs.shape[0]:
        raise DatasetError(f"{where}: frames, sources and array rows disagree; rebuild the cache")
    if check_sources:
        for frame, key in zip(frames, sources, strict=True):
            now = FrameSource.from_key(int(frame), key).key()
            if now != key:
                raise DatasetError(
                    f"{where}: frame {frame}: source files changed since the cache was built "
                    f"(path, size, mtime_ns was {key}, now {now}); rebuild the cache"
                )
    return SequenceCache(sequence, params, frames, sources, pairs, seq_dir / manifest["array"])


def _previous(seq_dir: Path, params: CacheInput) -> SequenceCache | None:
    """The existing cache if it is usable as a source of unchanged rows, else None."""
    if not (seq_dir / MANIFEST).exists():
        return None
    try:
        return open_sequence_cache(seq_dir.parent, seq_dir.name, params, check_sources=False)
    except DatasetError as err:
        log.info("%s: rebuilding everything: %s", seq_dir, err)
        return None


@dataclass(frozen=True)
class SequenceBuild:
    """What building one sequence did: rows decoded now and rows reused from the old array."""

    sequence: str
    decoded: int
    reused: int
    array: Path


def _digest(params: CacheInput, frames: list[int], keys: list[list[Any]]) -> str:
    text = json.dumps({"params": params.as_dict(), "frames": frames, "keys": keys})
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def build_sequence(
    seq_dir: Path,
    sources: Sequence[FrameSource],
    params: CacheInput,
    workers: int = 2,
    bar: tqdm | None = None,
) -> SequenceBuild:
    """Bring ``seq_dir`` up to date for ``sources``; decode only rows whose sources changed."""
    frames = [s.frame for s in sources]
    keys = [s.key() for s in sources]
    old = _previous(seq_dir, params)
    if old is not None and old.frames.tolist() == frames and old.sources == keys:
        if bar is not None:
            bar.update(len(sources))
        return SequenceBuild(seq_dir.name, 0, len(sources), old.array_path)
    reusable = {} if old is None else {json.dumps(k): i for i, k in enumerate(old.sources)}
    name = f"{params.prefix}-{_digest(params, frames, keys)}.npy"
    todo: list[int] = []
    with atomic_path(seq_dir / name) as tmp:
        out = np.lib.format.open_memmap(
            tmp, mode="w+", dtype=params.dtype, shape=(len(sources), *params.shape())
        )
        # The new file is sparse: on a full disk, writing its pages kills the process with
        # SIGBUS (no message, a temporary left behind). Claim the blocks now: ENOSPC instead.
        with open(tmp, "r+b") as fh:
            os.posix_fallocate(fh.fileno(), 0, os.fstat(fh.fileno()).st_size)
        for i, key in enumerate(keys):
            j = reusable.get(json.dumps(key))
            if j is None or old is None:  # (reusable is empty without an old cache)
                todo.append(i)
            else:
                out[i] = old.pairs[j]
        if bar is not None:
            bar.update(len(sources) - len(todo))

        def decode(i: int) -> np.ndarray:
            return params.decode(sources[i].paths)

        # cv2 (and numpy's large array operations) release the GIL, so threads use every core
        with ThreadPoolExecutor(max(1, workers)) as pool:
            for i, pair in zip(todo, pool.map(decode, todo), strict=True):
                out[i] = pair
                if bar is not None:
                    bar.update(1)
        out.flush()
        del out
    manifest = {
        "params": params.as_dict(),
        "array": name,
        "shape": [len(sources), *params.shape()],
        "frames": frames,
        "sources": keys,
    }
    write_text(seq_dir / MANIFEST, json.dumps(manifest, indent=1) + "\n")
    for stale in seq_dir.glob(f"{params.prefix}-*.npy"):
        if stale.name != name:
            stale.unlink(missing_ok=True)  # an open memory map of it stays valid on POSIX
    return SequenceBuild(seq_dir.name, len(todo), len(sources) - len(todo), seq_dir / name)


def build_cache(
    table_path: Path, out: Path, params: CacheInput, workers: int | None = None
) -> list[SequenceBuild]:
    """Cache every (sequence, frame) of the label table under ``out``; returns what was done."""
    table = read_rows(Path(table_path))
    require_sensor(
        table, Path(table_path), params.columns, f"the {params.name} preprocessing cache"
    )
    per_sequence = table_sources(table, str(table_path), params.columns)
    total = sum(len(v) for v in per_sequence.values())
    workers = workers or min(4, os.cpu_count() or 1)
    results = []
    with tqdm(total=total, desc="cache", unit=params.prefix[:-1], disable=None) as bar:
        for seq, sources in per_sequence.items():
            results.append(build_sequence(Path(out) / seq, sources, params, workers, bar))
    for r in results:
        log.info("cache %s: %d decoded, %d reused -> %s", r.sequence, r.decoded, r.reused, r.array)
    return results


def open_caches(
    cache_dir: Path, sequences: Iterable[str], params: CacheInput
) -> Mapping[str, SequenceCache]:
    """Open (and check) the caches of ``sequences``."""
    return {seq: open_sequence_cache(cache_dir, seq, params) for seq in sorted(set(sequences))}
