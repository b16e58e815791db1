"""Stereo frames checked before a SLAM system starts, so a bad file is named, not crashed on.

ORB-SLAM3 given an ``image_1`` frame of another size than its ``image_0`` aborts natively
(``vector::_M_default_append``) without naming the file; a truncated PNG makes it read an
empty image. Every pair is checked from the PNG's own structure, without decoding pixels: the
signature and ``IHDR`` chunk at the start (width, height, 8-bit greyscale) and the ``IEND``
chunk at the end (a file cut short by a full disk or an interrupted copy has none). That reads
about 40 bytes per file: a 4,541-frame KITTI sequence is checked in well under a second.
"""

from __future__ import annotations

import struct
from pathlib import Path

from slamperf.errors import KittiFormatError
from slamperf.kitti import KittiSequence

_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_IEND = b"\x00\x00\x00\x00IEND\xaeB`\x82"
_COLOUR = {0: "greyscale", 2: "RGB", 3: "palette", 4: "greyscale+alpha", 6: "RGBA"}


def png_size(path: Path) -> tuple[int, int]:
    """(height, width) of an 8-bit greyscale PNG that is complete; KittiFormatError naming
    ``path`` and what is wrong otherwise."""
    try:
        with path.open("rb") as fh:
            head = fh.read(33)
            fh.seek(0, 2)
            size = fh.tell()
            fh.seek(max(size - len(_IEND), 0))
            tail = fh.read()
    except OSError as err:
        raise KittiFormatError(f"{path}: cannot read: {err.strerror or err}") from err
    if len(head) < 33 or head[:8] != _SIGNATURE or head[12:16] != b"IHDR":
        raise KittiFormatError(f"{path}: not a PNG image ({size} bytes)")
    width, height, depth, colour = struct.unpack(">IIBB", head[16:26])
    if (depth, colour) != (8, 0):
        kind = f"{depth}-bit {_COLOUR.get(colour, f'colour type {colour}')}"
        raise KittiFormatError(f"{path}: {kind} PNG, expected 8-bit greyscale")
    if tail != _IEND:
        raise KittiFormatError(f"{path}: truncated PNG (no IEND chunk at its end, {size} bytes)")
    return height, width


def check_stereo_frames(seq: KittiSequence) -> tuple[int, int]:
    """Every image_0/image_1 frame readable and of one size; returns it as (height, width)."""
    first: tuple[int, int] | None = None
    first_path: Path | None = None
    for left, right in zip(seq.image_0, seq.image_1, strict=True):
        for path in (left, right):
            size = png_size(path)
            if first is None:
                first, first_path = size, path
            elif size != first:
                raise KittiFormatError(
                    f"{path}: {size[1]}x{size[0]} pixels, but {first_path} is "
                    f"{first[1]}x{first[0]}; every frame of both cameras must have one size"
                )
    if first is None:
        raise KittiFormatError(f"{seq.path}: no stereo frames")
    return first
