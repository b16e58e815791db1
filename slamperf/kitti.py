"""The KITTI odometry layout: the only module that knows its files and their text forms.

Layout: ``ROOT/sequences/XX/{image_0,image_1,velodyne}/NNNNNN.{png,bin}``, ``calib.txt``,
``times.txt`` and ``ROOT/poses/XX.txt``. Poses are (N, 4, 4) float64 camera-0-to-world
transforms in metres (KITTI stores the top 3×4 block row-major, 12 numbers a line).

Every reader validates strictly and raises :class:`KittiFormatError` naming the file, the
line and what was expected; nothing is truncated or padded. Writers are atomic and print
each float64 in its shortest round-trip form (``repr``), so write→read is bit-exact.
"""

from __future__ import annotations

import enum
import os
import re
from collections.abc import Sequence, Sized
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from slamperf.atomic import atomic_path, write_text
from slamperf.errors import KittiFormatError

PathLike = str | os.PathLike[str]

#: Largest accepted ``max|RᵀR − I|`` of a pose's rotation block. Real KITTI ground truth
#: (printed with 7 significant digits) reaches 2.8e-7 and ORB-SLAM2's float32 estimate
#: 8.2e-7; 1e-4 leaves ample room for files printed with ~5 digits while rejecting a
#: rotation scaled by more than 0.005 % or visibly sheared.
ROTATION_TOL = 1e-4
CALIB_KEYS = ("P0", "P1", "P2", "P3")
OPTIONAL_CALIB_KEYS = ("Tr",)
_FRAME_NAME = re.compile(r"^\d{6}$")


class Sensor(enum.Enum):
    """Per-frame sensor folders of a sequence and their file extension."""

    IMAGE_0 = "image_0"
    IMAGE_1 = "image_1"
    VELODYNE = "velodyne"

    @property
    def suffix(self) -> str:
        return ".bin" if self is Sensor.VELODYNE else ".png"


# --------------------------------------------------------------------------- text tables
def _read_text(path: Path) -> str:
    try:
        return path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise KittiFormatError(f"{path}: cannot read: {err}") from err


def _read_table(path: Path, ncols: Sequence[int], what: str) -> np.ndarray:
    """Parse a whitespace table whose rows all have the same count, one of ``ncols``.

    Returns (N, C) float64. Trailing blank lines are allowed (they carry no data); a blank
    line between rows, a row of another width, a non-numeric or non-finite value is an error.
    numpy's C parser does the work (23k KITTI poses in ~50 ms); only a file it refuses, or
    one whose row count shows skipped blank lines, is walked line by line to say where.
    """
    lines = _read_text(path).rstrip().splitlines()
    if not lines:
        raise KittiFormatError(f"{path}: empty file, expected {what}")
    try:
        table = np.loadtxt(lines, dtype=np.float64, comments=None, ndmin=2)
    except ValueError:
        table = None
    if table is None or len(table) != len(lines):
        _diagnose(path, lines, what)
        raise KittiFormatError(f"{path}: not a table of numbers ({what})")  # pragma: no cover
    if table.shape[1] not in ncols:
        expected = " or ".join(map(str, ncols))
        raise KittiFormatError(f"{path}:1: {table.shape[1]} columns, expected {expected} ({what})")
    nonfinite = np.argwhere(~np.isfinite(table))
    if len(nonfinite):
        i, j = nonfinite[0]
        token = lines[i].split()[j]
        raise KittiFormatError(f"{path}:{i + 1}: column {j + 1}: {token!r} is not finite ({what})")
    return table


def _diagnose(path: Path, lines: list[str], what: str) -> None:
    """Raise for the first line that breaks the table: width unlike line 1, or not a number."""
    width = len(lines[0].split())
    for n, line in enumerate(lines, start=1):
        tokens = line.split()
        if not tokens:
            raise KittiFormatError(f"{path}:{n}: empty line, expected {what}")
        if len(tokens) != width:
            raise KittiFormatError(
                f"{path}:{n}: {len(tokens)} columns, expected {width} like line 1 ({what})"
            )
        for j, token in enumerate(tokens, start=1):
            try:
                float(token)
            except ValueError:
                raise KittiFormatError(
                    f"{path}:{n}: column {j}: {token!r} is not a number ({what})"
                ) from None


def _format_rows(table: np.ndarray) -> str:
    """One line per row, floats in shortest round-trip form, single spaces."""
    return "".join(" ".join(map(repr, row)) + "\n" for row in table.tolist())


# --------------------------------------------------------------------------------- poses
def _check_rotations(poses: np.ndarray, where: str, first_line: int = 1) -> None:
    """Reject rotation blocks that are not orthonormal with det +1 (within ROTATION_TOL)."""
    rot = poses[:, :3, :3]
    err = np.abs(rot.transpose(0, 2, 1) @ rot - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(rot)
    bad = np.flatnonzero((err > ROTATION_TOL) | (np.abs(det - 1.0) > 3 * ROTATION_TOL))
    if len(bad):
        i = int(bad[0])
        raise KittiFormatError(
            f"{where}:{i + first_line}: rotation is not orthonormal "
            f"(max|RᵀR−I| = {err[i]:.3g}, det = {det[i]:.6g}; tolerance {ROTATION_TOL:g})"
        )


def _to_poses(rows: np.ndarray) -> np.ndarray:
    poses = np.zeros((len(rows), 4, 4))
    poses[:, :3, :] = rows.reshape(-1, 3, 4)
    poses[:, 3, 3] = 1.0
    return poses


def read_poses(path: PathLike) -> np.ndarray:
    """Read a 12-column KITTI pose file → (N, 4, 4) float64, camera-0 frame, metres."""
    path = Path(path)
    poses = _to_poses(_read_table(path, (12,), "12 pose values (3×4 row-major)"))
    _check_rotations(poses, str(path))
    return poses


def read_indexed_poses(path: PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read 12-column (frames 0..N-1) or 13-column (frame index first) poses.

    Returns ``frames`` (N,) int64, strictly increasing, and ``poses`` (N, 4, 4) float64.
    """
    path = Path(path)
    table = _read_table(path, (12, 13), "12 pose values, optionally after a frame index")
    if table.shape[1] == 12:
        frames = np.arange(len(table), dtype=np.int64)
    else:
        col = table[:, 0]
        bad = np.flatnonzero((col != np.round(col)) | (col < 0) | (col > 2**53))
        if len(bad):
            value = float(col[bad[0]])
            raise KittiFormatError(
                f"{path}:{bad[0] + 1}: frame index {value!r} is not a non-negative integer"
            )
        frames = col.astype(np.int64)
        bad = np.flatnonzero(np.diff(frames) <= 0)
        if len(bad):
            i = int(bad[0]) + 1
            raise KittiFormatError(
                f"{path}:{i + 1}: frame {frames[i]} after {frames[i - 1]}, "
                "expected strictly increasing frame indices"
            )
        table = table[:, 1:]
    poses = _to_poses(table)
    _check_rotations(poses, str(path))
    return frames, poses


def write_poses(
    path: PathLike, poses: np.ndarray, frames: Sequence[int] | np.ndarray | None = None
) -> None:
    """Write (N, 4, 4) poses atomically: 12 columns, or 13 (frame index first) with ``frames``.

    The poses must be what :func:`read_poses` accepts (finite, orthonormal rotations; last row
    0 0 0 1 within 1e-9), so a written file always reads back, its 3×4 blocks bit-exactly.
    """
    path = Path(path)
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) == 0:
        raise KittiFormatError(f"{path}: poses of shape {poses.shape}, expected (N>0, 4, 4)")
    if not np.isfinite(poses).all():
        raise KittiFormatError(f"{path}: poses contain NaN or inf")
    # The last row is implicit in the file; accept round-off from inverting or composing.
    if np.abs(poses[:, 3] - [0.0, 0.0, 0.0, 1.0]).max() > 1e-9:
        raise KittiFormatError(f"{path}: poses whose last row is not 0 0 0 1 (within 1e-9)")
    _check_rotations(poses, f"{path} (pose index)", first_line=0)
    table = poses[:, :3, :].reshape(-1, 12)
    if frames is None:
        write_text(path, _format_rows(table))
        return
    idx = np.asarray(frames)
    if idx.shape != (len(poses),) or not np.issubdtype(idx.dtype, np.integer):
        raise KittiFormatError(
            f"{path}: frames of shape {idx.shape} and dtype {idx.dtype}, "
            f"expected ({len(poses)},) integers"
        )
    if (idx < 0).any() or (np.diff(idx) <= 0).any():
        raise KittiFormatError(f"{path}: frames must be non-negative and strictly increasing")
    lines = (
        f"{int(f)} {' '.join(map(repr, row))}\n" for f, row in zip(idx, table.tolist(), strict=True)
    )
    write_text(path, "".join(lines))


# --------------------------------------------------------------------------------- times
def read_times(path: PathLike) -> np.ndarray:
    """Read ``times.txt`` → (N,) float64 seconds since the sequence start, increasing."""
    path = Path(path)
    times = _read_table(path, (1,), "one timestamp in seconds")[:, 0]
    bad = np.flatnonzero(np.diff(times) <= 0)
    if len(bad):
        i = int(bad[0]) + 1
        now, before = float(times[i]), float(times[i - 1])
        raise KittiFormatError(
            f"{path}:{i + 1}: time {now!r} after {before!r}, expected increasing"
        )
    return times


def write_times(path: PathLike, times: Sequence[float] | np.ndarray) -> None:
    """Write (N,) seconds atomically, one per line (shortest round-trip form)."""
    times = np.asarray(times, dtype=np.float64)
    if times.ndim != 1 or len(times) == 0 or not np.isfinite(times).all():
        raise KittiFormatError(f"{path}: times must be a non-empty finite 1-D array")
    if (np.diff(times) <= 0).any():
        raise KittiFormatError(f"{path}: times must be strictly increasing")
    write_text(path, _format_rows(times[:, None]))


# --------------------------------------------------------------------------------- calib
@dataclass(frozen=True)
class Calib:
    """Rectified stereo calibration of one sequence.

    ``P0..P3``: (3, 4) projection matrices of cameras 0–3 (pixels, from the rectified cam-0
    frame); ``Tr``: (4, 4) velodyne→cam-0 transform in metres, ``None`` when absent.
    """

    P0: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    P3: np.ndarray
    Tr: np.ndarray | None = None

    @property
    def fx(self) -> float:
        return float(self.P0[0, 0])

    @property
    def fy(self) -> float:
        return float(self.P0[1, 1])

    @property
    def cx(self) -> float:
        return float(self.P0[0, 2])

    @property
    def cy(self) -> float:
        return float(self.P0[1, 2])

    @property
    def baseline(self) -> float:
        """Stereo baseline cam0–cam1 in metres: P1[0,3] = −fx·b."""
        return float(-self.P1[0, 3] / self.P1[0, 0])


def read_calib(path: PathLike) -> Calib:
    """Read ``calib.txt`` (``KEY: 12 numbers`` lines; P0–P3 required, Tr optional)."""
    path = Path(path)
    values: dict[str, np.ndarray] = {}
    lines = _read_text(path).splitlines()
    for n, line in enumerate(lines, start=1):
        if not line.strip():
            if any(rest.strip() for rest in lines[n:]):
                raise KittiFormatError(f"{path}:{n}: empty line, expected 'KEY: 12 numbers'")
            break
        key, sep, rest = line.partition(":")
        key = key.strip()
        if not sep or key not in CALIB_KEYS + OPTIONAL_CALIB_KEYS:
            raise KittiFormatError(
                f"{path}:{n}: expected 'KEY: 12 numbers' with KEY in "
                f"{', '.join(CALIB_KEYS + OPTIONAL_CALIB_KEYS)}, got {line[:40]!r}"
            )
        if key in values:
            raise KittiFormatError(f"{path}:{n}: duplicate key {key}")
        tokens = rest.split()
        try:
            row = np.array(tokens, dtype=np.float64)
        except ValueError:
            raise KittiFormatError(f"{path}:{n}: {key}: values are not all numbers") from None
        if len(row) != 12 or not np.isfinite(row).all():
            raise KittiFormatError(
                f"{path}:{n}: {key}: {len(row)} values, expected 12 finite numbers"
            )
        values[key] = row.reshape(3, 4)
    missing = [k for k in CALIB_KEYS if k not in values]
    if missing:
        raise KittiFormatError(f"{path}: missing calibration key(s) {', '.join(missing)}")
    for key in CALIB_KEYS:
        if values[key][0, 0] <= 0:
            raise KittiFormatError(f"{path}: {key}: fx = {values[key][0, 0]!r}, expected > 0")
    tr = None
    if "Tr" in values:
        tr = np.eye(4)
        tr[:3] = values.pop("Tr")
        _check_rotations(tr[None], f"{path} (Tr)", first_line=0)
    return Calib(**values, Tr=tr)


def write_calib(path: PathLike, calib: Calib) -> None:
    """Write ``calib.txt`` in KITTI's text form, atomically (Tr only when present)."""
    mats = {k: getattr(calib, k) for k in CALIB_KEYS}
    if calib.Tr is not None:
        mats["Tr"] = calib.Tr[:3]
    lines = []
    for key, mat in mats.items():
        mat = np.asarray(mat, dtype=np.float64)
        if mat.shape != (3, 4):
            raise KittiFormatError(f"{path}: {key} of shape {mat.shape}, expected (3, 4)")
        lines.append(f"{key}: {' '.join(map(repr, mat.ravel().tolist()))}\n")
    write_text(path, "".join(lines))


# ------------------------------------------------------------------------- frame files
def list_frames(seq_dir: PathLike, sensor: Sensor | str) -> list[Path]:
    """Sorted frame files ``NNNNNN.png|bin`` of one sensor folder, numbered 0..N-1 without gaps."""
    try:
        sensor = Sensor(sensor)
    except ValueError:
        known = ", ".join(s.value for s in Sensor)
        raise KittiFormatError(f"unknown sensor {sensor!r}, expected one of {known}") from None
    folder = Path(seq_dir) / sensor.value
    if not folder.is_dir():
        raise KittiFormatError(f"{folder}: no such directory")
    files = sorted(p for p in folder.iterdir() if p.suffix == sensor.suffix)
    for p in files:
        if not _FRAME_NAME.match(p.stem):
            raise KittiFormatError(f"{p}: not a frame file, expected NNNNNN{sensor.suffix}")
    for i, p in enumerate(files):
        if int(p.stem) != i:
            raise KittiFormatError(
                f"{folder}: frame {i:06d}{sensor.suffix} is missing (next is {p.name}); "
                "expected frames numbered from 0 without gaps"
            )
    return files


def load_image(path: PathLike) -> np.ndarray:
    """Load an 8-bit single-channel PNG → (H, W) uint8, as KITTI stores grayscale frames."""
    path = Path(path)
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED) if path.is_file() else None
    if image is None:
        raise KittiFormatError(f"{path}: cannot read as an image")
    if image.ndim != 2 or image.dtype != np.uint8:
        channels = 1 if image.ndim == 2 else image.shape[2]
        raise KittiFormatError(
            f"{path}: {channels}-channel {image.dtype} image, expected 8-bit grayscale"
        )
    return image


def load_velodyne(path: PathLike) -> np.ndarray:
    """Load a velodyne scan → (N, 4) float32 x, y, z (metres, velodyne frame), reflectance."""
    path = Path(path)
    try:
        size = path.stat().st_size
    except OSError as err:
        raise KittiFormatError(f"{path}: cannot read: {err}") from err
    if size == 0 or size % 16:
        raise KittiFormatError(
            f"{path}: {size} bytes, expected a non-zero multiple of 16 (4 float32 per point)"
        )
    points = np.fromfile(path, dtype="<f4").reshape(-1, 4)
    if not np.isfinite(points).all():
        row = int(np.flatnonzero(~np.isfinite(points).all(axis=1))[0])
        raise KittiFormatError(f"{path}: point {row} is not finite")
    return points


def write_velodyne(path: PathLike, points: np.ndarray) -> None:
    """Write (N, 4) points as little-endian float32 x, y, z, reflectance, atomically."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 4 or len(points) == 0:
        raise KittiFormatError(f"{path}: points of shape {points.shape}, expected (N>0, 4)")
    data = points.astype("<f4")
    if not np.isfinite(data).all():
        raise KittiFormatError(f"{path}: points contain NaN or inf (after float32 cast)")
    with atomic_path(path) as tmp:
        data.tofile(tmp)


# ------------------------------------------------------------------------------ sequence
@dataclass(frozen=True)
class KittiSequence:
    """One validated sequence folder: every present sensor has one file per timestamp.

    A sensor's tuple is empty when its folder is absent: camera-only downloads have no
    ``velodyne``, mono ones no ``image_1``, lidar-only sequences (a lidar study) no images;
    each backend refuses a sequence without the sensor it needs. ``poses`` is the ground
    truth from ``ROOT/poses/XX.txt`` when that exists.
    """

    sequence_id: str
    path: Path
    calib: Calib
    times: np.ndarray
    image_0: tuple[Path, ...] = ()
    image_1: tuple[Path, ...] = ()
    velodyne: tuple[Path, ...] = ()
    poses: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.times)

    @property
    def poses_path(self) -> Path:
        return self.path.parent.parent / "poses" / f"{self.sequence_id}.txt"


def _check_count(what: str, items: Sized, n: int, times_path: Path) -> None:
    if len(items) != n:
        raise KittiFormatError(f"{what}: {len(items)} entries but {times_path} has {n} timestamps")


def open_sequence(seq_dir: PathLike) -> KittiSequence:
    """Open ``ROOT/sequences/XX`` and check that images, scans, times and poses agree in count.

    Any of the sensor folders may be absent, not all of them.
    """
    path = Path(seq_dir)
    if not path.is_dir():
        raise KittiFormatError(f"{path}: no such sequence directory")
    times_path = path / "times.txt"
    times = read_times(times_path)
    calib = read_calib(path / "calib.txt")
    frames: dict[str, tuple[Path, ...]] = {}
    for sensor in Sensor:
        folder = path / sensor.value
        if folder.exists():
            frames[sensor.value] = tuple(list_frames(path, sensor))
            _check_count(str(folder), frames[sensor.value], len(times), times_path)
    if not frames:
        raise KittiFormatError(
            f"{path}: no sensor folder, expected at least one of "
            + ", ".join(s.value for s in Sensor)
        )
    seq = KittiSequence(
        path.name,
        path,
        calib,
        times,
        image_0=frames.get(Sensor.IMAGE_0.value, ()),
        image_1=frames.get(Sensor.IMAGE_1.value, ()),
        velodyne=frames.get(Sensor.VELODYNE.value, ()),
    )
    if seq.poses_path.exists():
        poses = read_poses(seq.poses_path)
        _check_count(str(seq.poses_path), poses, len(times), times_path)
        seq = KittiSequence(path.name, path, calib, times, poses=poses, **frames)
    return seq
