"""DBoW2 ORB vocabularies: build one from images, and check one before ORB-SLAM loads it.

ORB-SLAM needs a bag-of-words vocabulary. The official ``ORBvoc.txt`` cannot be downloaded
here, so :func:`build_vocabulary` makes one from OpenCV ORB descriptors of training images by
hierarchical k-majority clustering (k-medians under the Hamming distance, bitwise majority as
the centre), the way DBoW2 builds its trees, and writes DBoW2's text format:

- first line ``k L scoring weighting`` (we write scoring 0 = L1 norm, weighting 0 = TF-IDF);
- then one row per node except the root, parents before children:
  ``parent_id is_leaf d0 ... d31 weight`` (node ids are row numbers, root = 0; the descriptor is
  32 bytes in decimal; the weight is the word's idf ``log(N_images / n_images_with_word)``
  for leaves and 0 for inner nodes).

The C++ loader does almost no checking (a bad row reads garbage or crashes the process), so
:func:`check_vocabulary` validates a file completely before it reaches the core.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from tqdm import tqdm

from slamperf.atomic import atomic_path
from slamperf.errors import SlamError

log = logging.getLogger(__name__)

DESCRIPTOR_BYTES = 32
_POPCOUNT = np.array([bin(i).count("1") for i in range(256)], dtype=np.uint16)


@dataclass(frozen=True)
class VocabularyInfo:
    """Summary of a checked vocabulary file."""

    path: Path
    k: int
    levels: int
    scoring: int
    weighting: int
    nodes: int  # excluding the root
    words: int


def hamming(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamming distances between descriptors ``a`` (N, 32) and ``b`` (M, 32) uint8 -> (N, M)."""
    return _POPCOUNT[a[:, None, :] ^ b[None, :, :]].sum(axis=-1, dtype=np.int32)


def _majority(desc: np.ndarray) -> np.ndarray:
    """Bitwise majority (ties to 1, as DBoW2's FORB::meanValue) of (N, 32) uint8 -> (32,)."""
    bits = np.unpackbits(desc, axis=1)
    return np.packbits(bits.sum(axis=0) * 2 >= len(desc)).astype(np.uint8)


def _kmajority(desc: np.ndarray, k: int, rng: np.random.Generator, iters: int = 10) -> np.ndarray:
    """Cluster (N, 32) descriptors into ``k`` groups; returns (N,) labels in 0..k-1.

    Seeds with k-means++ under the Hamming distance, then alternates assignment and
    bitwise-majority centres until the labels stop changing.
    """
    centres = [desc[rng.integers(len(desc))]]
    dist = hamming(desc, centres[0][None])[:, 0].astype(np.float64)
    for _ in range(1, k):
        weights = dist**2
        total = weights.sum()
        if total == 0:
            break
        centres.append(desc[rng.choice(len(desc), p=weights / total)])
        dist = np.minimum(dist, hamming(desc, centres[-1][None])[:, 0])
    cent = np.stack(centres)
    labels = np.full(len(desc), -1)
    for _ in range(iters):
        new = hamming(desc, cent).argmin(axis=1)
        if np.array_equal(new, labels):
            break
        labels = new
        cent = np.stack(
            [
                _majority(desc[labels == j]) if np.any(labels == j) else cent[j]
                for j in range(len(cent))
            ]
        )
    return labels


def orb_descriptors(images: Sequence[np.ndarray], n_features: int = 1000) -> list[np.ndarray]:
    """ORB descriptors per image, each (n_i, 32) uint8, with OpenCV's ORB (as ORB-SLAM uses)."""
    import cv2

    orb = cv2.ORB.create(nfeatures=n_features)
    out = []
    for img in tqdm(images, desc="ORB descriptors", unit="image", leave=False):
        _, desc = orb.detectAndCompute(img, None)
        out.append(desc if desc is not None else np.empty((0, DESCRIPTOR_BYTES), np.uint8))
    return out


def build_vocabulary(
    descriptors: Sequence[np.ndarray], out: Path, k: int = 10, levels: int = 3, seed: int = 0
) -> VocabularyInfo:
    """Build a k-ary tree of depth ``levels`` from per-image descriptors and write it atomically.

    ``descriptors``: one (n_i, 32) uint8 array per training image; image membership gives the
    idf weights. Raises :class:`SlamError` when there are no descriptors at all.
    """
    if not 2 <= k <= 20 or not 1 <= levels <= 10:
        raise SlamError(f"vocabulary: k={k}, levels={levels}; expected 2 <= k <= 20, 1 <= L <= 10")
    if not descriptors or sum(len(d) for d in descriptors) == 0:
        raise SlamError("vocabulary: the training images gave no ORB descriptors (blank images?)")
    desc = np.concatenate([d for d in descriptors if len(d)]).astype(np.uint8)
    image_of = np.concatenate([np.full(len(d), i) for i, d in enumerate(descriptors) if len(d)])
    rng = np.random.default_rng(seed)
    # rows: (parent, is_leaf, descriptor, member indices); node id = row number + 1.
    rows: list[list] = []
    queue: list[tuple[int, np.ndarray, int]] = [(0, np.arange(len(desc)), 0)]
    while queue:
        parent, members, depth = queue.pop(0)
        if len(members) <= k:
            groups = [members[i : i + 1] for i in range(len(members))]
        else:
            labels = _kmajority(desc[members], k, rng)
            groups = [members[labels == j] for j in range(k) if np.any(labels == j)]
        for group in groups:
            leaf = depth + 1 == levels or len(group) <= 1
            rows.append([parent, leaf, _majority(desc[group]), group])
            if not leaf:
                queue.append((len(rows), group, depth + 1))
    n_images = len(descriptors)
    lines = [f"{k} {levels} 0 0"]
    for parent, leaf, centre, group in rows:
        weight = 0.0
        if leaf:
            weight = math.log(n_images / len(np.unique(image_of[group])))
        lines.append(f"{parent} {int(leaf)} {' '.join(map(str, centre))} {weight:.6f}")
    with atomic_path(out) as tmp:
        # No trailing newline: DBoW2's loader would read an empty line as one more node.
        tmp.write_text("\n".join(lines))
    info = check_vocabulary(out)
    log.info(
        "vocabulary %s: %d nodes, %d words from %d images", out, info.nodes, info.words, n_images
    )
    return info


def check_vocabulary(path: Path) -> VocabularyInfo:
    """Validate a DBoW2 text vocabulary completely; raises :class:`SlamError` naming the line.

    Checks the header ranges DBoW2 accepts, that every row has parent, leaf flag, 32 bytes
    and a weight, that parents exist before their children, and that there is at least one word.
    """
    path = Path(path)
    if not path.is_file():
        raise SlamError(f"{path}: vocabulary file not found")
    if path.suffix == ".bin":
        raise SlamError(f"{path}: binary vocabularies are not supported; expected DBoW2 text")
    with path.open("rb") as fh:
        header = fh.readline().decode("ascii", "replace").split()
    if len(header) != 4 or not all(h.lstrip("-").isdigit() for h in header):
        raise SlamError(
            f"{path}:1: header {' '.join(header)!r}; expected 'k L scoring weighting' (4 integers)"
        )
    k, levels, scoring, weighting = map(int, header)
    if not (2 <= k <= 20 and 1 <= levels <= 10 and 0 <= scoring <= 5 and 0 <= weighting <= 3):
        raise SlamError(
            f"{path}:1: header k={k} L={levels} scoring={scoring} weighting={weighting}; expected "
            "2<=k<=20, 1<=L<=10, 0<=scoring<=5, 0<=weighting<=3"
        )
    ncols = 3 + DESCRIPTOR_BYTES
    try:
        table = pd.read_csv(
            path,
            sep=" ",
            header=None,
            skiprows=1,
            dtype=np.float64,
            skip_blank_lines=False,
            names=range(ncols + 1),
            engine="c",
        )
    except (ValueError, pd.errors.ParserError) as err:
        raise SlamError(f"{path}: not a DBoW2 text vocabulary ({err})") from err
    values = table.to_numpy()
    if len(values) == 0:
        raise SlamError(f"{path}: no nodes after the header; expected one row per node")
    bad_width = np.isnan(values[:, :ncols]).any(axis=1) | ~np.isnan(values[:, ncols])
    _fail_first(path, bad_width, f"expected {ncols} fields: parent is_leaf d0..d31 weight")
    ids = np.arange(1, len(values) + 1)
    parent, leaf, desc = values[:, 0], values[:, 1], values[:, 2 : 2 + DESCRIPTOR_BYTES]
    _fail_first(
        path,
        (parent != np.round(parent)) | (parent < 0) | (parent >= ids),
        "parent id must be an earlier node id (root = 0)",
    )
    _fail_first(path, ~np.isin(leaf, (0, 1)), "is_leaf must be 0 or 1")
    _fail_first(
        path,
        ((desc < 0) | (desc > 255) | (desc != np.round(desc))).any(axis=1),
        "descriptor bytes must be integers 0..255",
    )
    _fail_first(path, ~np.isfinite(values[:, ncols - 1]), "weight must be a finite number")
    parents = parent.astype(np.int64)
    _fail_first(
        path,
        (parents > 0) & (leaf[np.maximum(parents - 1, 0)] == 1),
        "the parent is a leaf; a leaf node cannot have children",
    )
    words = int((leaf == 1).sum())
    if words == 0:
        raise SlamError(f"{path}: no leaf nodes (words); expected at least one row with is_leaf 1")
    return VocabularyInfo(path, k, levels, scoring, weighting, len(values), words)


def _fail_first(path: Path, bad: np.ndarray, expected: str) -> None:
    if np.any(bad):
        line = int(np.argmax(bad)) + 2  # 1-based, after the header
        raise SlamError(f"{path}:{line}: malformed vocabulary row; {expected}")
