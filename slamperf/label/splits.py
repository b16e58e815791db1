"""Train/validation(/test) splits of labelled frames: random, sequence, loso, block.

- ``random``: the paper's seeded 80/20 frame-level split. Leaks near-duplicate neighbours;
  the leakage report says how much.
- ``sequence``: whole sequences named in the config held out for validation (and test).
- ``loso``: leave-one-sequence-out; fold f validates on the f-th sequence (sorted by name)
  and trains on the rest. The table's ``split`` column holds the fold number.
- ``block``: contiguous blocks of ``block_size`` frames (``frame // block_size`` within each
  sequence), a seeded ``val_fraction`` of them for validation; training frames within
  ``guard`` frames of a validation frame become ``guard`` and are used for nothing.

With ``unseen`` (condition names; not with ``loso``, whose column holds fold numbers),
training frames under any of those conditions become ``unseen`` and are used for nothing
either, while validation and test frames keep them: the model is then evaluated on a
condition it never saw (the out-of-distribution flag's question).

Every split is checked: unknown sequence names, overlaps and empty parts are errors.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from slamperf.errors import LabelError
from slamperf.label.leakage import near_train


class SplitKind(enum.Enum):
    """How frames are divided between training and evaluation."""

    RANDOM = "random"
    SEQUENCE = "sequence"
    LOSO = "loso"
    BLOCK = "block"


class Part(enum.Enum):
    """Role of a frame within one split (or fold)."""

    TRAIN = "train"
    VAL = "val"
    TEST = "test"
    GUARD = "guard"
    UNSEEN = "unseen"


@dataclass(frozen=True)
class SplitConfig:
    """The ``labels.split`` config section as typed values (see labels.schema.json)."""

    kind: SplitKind = SplitKind.RANDOM
    seed: int = 0
    val_fraction: float = 0.2
    val_sequences: tuple[str, ...] = ()
    test_sequences: tuple[str, ...] = ()
    block_size: int = 100
    guard: int = 10
    unseen: tuple[str, ...] = ()

    @classmethod
    def from_dict(cls, section: Mapping[str, Any]) -> SplitConfig:
        """Build from an already schema-validated mapping (missing keys take defaults)."""
        values = dict(section)
        if "kind" in values:
            values["kind"] = SplitKind(values["kind"])
        for key in ("val_sequences", "test_sequences", "unseen"):
            if key in values:
                values[key] = tuple(str(s) for s in values[key])
        return cls(**values)

    def as_dict(self) -> dict[str, Any]:
        """Plain JSON-ready form (the inverse of :meth:`from_dict`)."""
        return {
            "kind": self.kind.value,
            "seed": self.seed,
            "val_fraction": self.val_fraction,
            "val_sequences": list(self.val_sequences),
            "test_sequences": list(self.test_sequences),
            "block_size": self.block_size,
            "guard": self.guard,
            **({"unseen": list(self.unseen)} if self.unseen else {}),  # absent: as before
        }


@dataclass(frozen=True)
class Fold:
    """One train/evaluation division of the N rows: ``parts`` maps Part → (N,) bool mask."""

    index: int | None
    held_out: tuple[str, ...]
    parts: dict[Part, np.ndarray] = field(default_factory=dict)

    @property
    def name(self) -> str:
        return "all" if self.index is None else f"fold {self.index}"


@dataclass(frozen=True)
class Split:
    """A split of N rows: the table's ``split`` column and the fold(s) it encodes.

    ``column`` (N,) holds part names (str) or, for loso, fold numbers (int64); ``folds`` has
    one fold (``index`` None) or, for loso, one per sequence.
    """

    kind: SplitKind
    column: np.ndarray
    folds: tuple[Fold, ...]


def _parts_column(parts: dict[Part, np.ndarray], n: int) -> np.ndarray:
    column = np.full(n, Part.TRAIN.value, dtype=object)
    for part, mask in parts.items():
        column[mask] = part.value
    return column


def _require(parts: dict[Part, np.ndarray], kind: SplitKind, detail: str) -> None:
    for part in (Part.TRAIN, Part.VAL):
        if not parts[part].any():
            raise LabelError(f"split {kind.value!r}: the {part.value} part is empty ({detail})")


def _check_names(names: tuple[str, ...], available: list[str], key: str) -> None:
    missing = [s for s in names if s not in available]
    if missing:
        raise LabelError(
            f"labels.split.{key}: sequence(s) {', '.join(missing)} do not exist in the table; "
            f"available: {', '.join(available)}"
        )


def _random(sequences: np.ndarray, cfg: SplitConfig) -> dict[Part, np.ndarray]:
    n = len(sequences)
    n_val = round(cfg.val_fraction * n)
    val = np.zeros(n, dtype=bool)
    val[np.random.default_rng(cfg.seed).permutation(n)[:n_val]] = True
    parts = {Part.TRAIN: ~val, Part.VAL: val}
    _require(parts, cfg.kind, f"{n} frames, val_fraction {cfg.val_fraction}")
    return parts


def _sequence(sequences: np.ndarray, cfg: SplitConfig) -> dict[Part, np.ndarray]:
    available = sorted(set(sequences.tolist()))
    if not cfg.val_sequences:
        raise LabelError(
            "labels.split.val_sequences: empty, the 'sequence' split needs at least one"
        )
    _check_names(cfg.val_sequences, available, "val_sequences")
    _check_names(cfg.test_sequences, available, "test_sequences")
    both = sorted(set(cfg.val_sequences) & set(cfg.test_sequences))
    if both:
        raise LabelError(f"labels.split: sequence(s) {', '.join(both)} in both val and test")
    val = np.isin(sequences, cfg.val_sequences)
    test = np.isin(sequences, cfg.test_sequences)
    parts = {Part.TRAIN: ~(val | test), Part.VAL: val}
    if cfg.test_sequences:
        parts[Part.TEST] = test
    _require(parts, cfg.kind, f"sequences {', '.join(available)}")
    return parts


def _block(seq_codes: np.ndarray, frames: np.ndarray, cfg: SplitConfig) -> dict[Part, np.ndarray]:
    block = frames // cfg.block_size
    keys, block_of_row = np.unique(
        np.stack([seq_codes, block], axis=1), axis=0, return_inverse=True
    )
    block_of_row = block_of_row.ravel()
    n_blocks = len(keys)
    if n_blocks < 2:
        raise LabelError(
            f"split 'block': {n_blocks} block of {cfg.block_size} frames, need at least 2 "
            "(lower labels.split.block_size)"
        )
    n_val = min(max(1, round(cfg.val_fraction * n_blocks)), n_blocks - 1)
    val_blocks = np.random.default_rng(cfg.seed).permutation(n_blocks)[:n_val]
    val = np.isin(block_of_row, val_blocks)
    guard = near_train(seq_codes, frames, val, ~val, cfg.guard)  # guard 0: none within ±0
    parts = {Part.TRAIN: ~val & ~guard, Part.VAL: val, Part.GUARD: guard}
    _require(parts, cfg.kind, f"{n_blocks} blocks, guard {cfg.guard} frames")
    return parts


def _hold_back(parts: dict[Part, np.ndarray], unseen: np.ndarray, cfg: SplitConfig) -> None:
    """Training rows under an ``unseen`` condition (``unseen`` (N,) bool) leave training."""
    parts[Part.UNSEEN] = parts[Part.TRAIN] & unseen
    parts[Part.TRAIN] = parts[Part.TRAIN] & ~unseen
    _require(parts, cfg.kind, f"labels.split.unseen {', '.join(cfg.unseen)} covers every one")


def make_split(
    sequences: np.ndarray,
    frames: np.ndarray,
    cfg: SplitConfig,
    unseen: np.ndarray | None = None,
) -> Split:
    """Split N labelled rows, given their (N,) sequence names and (N,) frame numbers;
    ``unseen`` (N,) bool: the rows under a condition of ``cfg.unseen`` (module docstring)."""
    sequences = np.asarray(sequences).astype(str)
    frames = np.asarray(frames, dtype=np.int64)
    n = len(sequences)
    if n == 0:
        raise LabelError("split: no labelled frames to split")
    names, seq_codes = np.unique(sequences, return_inverse=True)
    if cfg.unseen and (unseen is None or len(unseen) != n):
        raise LabelError("labels.split.unseen: the rows' conditions are needed (one per row)")
    if cfg.kind is SplitKind.LOSO:
        if cfg.unseen:
            raise LabelError(
                "labels.split.unseen: not with kind 'loso' (its split column holds fold "
                "numbers); use 'sequence' with the condition's sequences held out"
            )
        if len(names) < 2:
            raise LabelError(
                f"split 'loso': only one sequence ({names[0]}), need at least 2 to leave one out"
            )
        folds = tuple(
            Fold(i, (str(name),), {Part.TRAIN: seq_codes != i, Part.VAL: seq_codes == i})
            for i, name in enumerate(names)
        )
        return Split(cfg.kind, seq_codes.astype(np.int64), folds)
    if cfg.kind is SplitKind.RANDOM:
        parts = _random(sequences, cfg)
        held: tuple[str, ...] = ()
    elif cfg.kind is SplitKind.SEQUENCE:
        parts = _sequence(sequences, cfg)
        held = cfg.val_sequences + cfg.test_sequences
    else:
        parts = _block(seq_codes, frames, cfg)
        held = ()
    if cfg.unseen:
        assert unseen is not None  # checked above
        _hold_back(parts, np.asarray(unseen, dtype=bool), cfg)
    return Split(cfg.kind, _parts_column(parts, n), (Fold(None, held, parts),))
