"""Leakage report: how many evaluation frames have a training frame within ±k frames.

Consecutive video frames are near-duplicates (KITTI moves ~1 m between frames), so a frame
split that puts frame i in validation and frame i±1 in training scores the model on data it
has practically seen. This module counts that, per split part, so the number is in the
sidecar and printed by the CLI instead of hidden.
"""

from __future__ import annotations

import numpy as np


def near_train(
    seq_codes: np.ndarray, frames: np.ndarray, train: np.ndarray, query: np.ndarray, k: int
) -> np.ndarray:
    """(N,) bool: rows in ``query`` with a ``train`` row of the same sequence within ±k frames.

    ``seq_codes`` (N,) int sequence ids, ``frames`` (N,) int frame numbers, ``train`` and
    ``query`` (N,) bool masks. Sequences are laid end to end on one frame axis with a gap
    wider than k, so a single sorted search answers all sequences at once.
    """
    out = np.zeros(len(frames), dtype=bool)
    if not train.any() or not query.any():
        return out
    span = int(frames.max()) + 2 * k + 2
    key = seq_codes.astype(np.int64) * span + frames.astype(np.int64)
    train_keys = np.sort(key[train])
    q = key[query]
    pos = np.searchsorted(train_keys, q)
    before = train_keys[np.maximum(pos - 1, 0)]
    after = train_keys[np.minimum(pos, len(train_keys) - 1)]
    dist = np.minimum(np.abs(q - before), np.abs(after - q))
    out[np.flatnonzero(query)] = dist <= k
    return out


def leakage_report(
    seq_codes: np.ndarray,
    frames: np.ndarray,
    train: np.ndarray,
    parts: dict[str, np.ndarray],
    ks: tuple[int, ...],
    kind: str,
) -> dict[str, object]:
    """Counts per evaluation part and k, with a plain-words ``note`` when frames leak.

    ``parts`` maps a part name (``val``, ``test``) to its (N,) bool mask; ``kind`` is the
    split kind, named in the note.
    """
    report: dict[str, object] = {}
    worst = (0.0, "", 0)
    for name, mask in parts.items():
        n = int(mask.sum())
        per_k = {}
        for k in ks:
            leaky = int(near_train(seq_codes, frames, train, mask, k).sum())
            fraction = leaky / n if n else 0.0
            per_k[str(k)] = {"frames": n, "with_train_neighbour": leaky, "fraction": fraction}
            if fraction > worst[0]:
                worst = (fraction, name, k)
        report[name] = per_k
    fraction, name, k = worst
    if fraction == 0.0:
        note = f"{kind} split: no evaluation frame has a training frame within ±{max(ks)} frames"
    else:
        note = (
            f"{kind} split: {fraction:.1%} of {name} frames have a training frame within ±{k} "
            "frame(s) of the same sequence — near-duplicate neighbours leak into evaluation, "
            "so its scores are optimistic"
        )
        if kind == "random":
            note += " (expected for a random frame-level split: nearly every frame leaks)"
    report["note"] = note
    return report
