"""A really trained default model for the latency benchmark, built once and cached.

Quantisation's price can only be read off a model that learned something: an untrained
network's near-uniform outputs hide it, and a hand-fitted stand-in is no evidence. This
builds the project's own chain on synthetic data, each step skipped when its output
exists (every step writes atomically, so a present output is a complete one):

    slamperf synth (4 sequences x 240 frames) -> slamperf slam vocabulary
    -> slamperf slam run --backend orbslam3 (each sequence) -> slamperf label build
    (sequence split, 03 held out for validation) -> slamperf.train.train.train
    (AlexNet at the default input size, all layers, from scratch: no ImageNet weights offline)

Everything lands in ``results/bench/latency_model/`` (``world/``, ``voc.txt``, ``runs/``,
``labels.parquet``, ``train/``); a rerun reuses it. About 12 min on the 2 shared cores of
an AVX2 EPYC (world and labels ~4 min, 12 epochs at 64x208 ~35 s each).

The recipe was chosen on validation quality (the SGD model below passed the int8 rule in
both variants, Adam's only in the dynamic one, so the choice made int8 harder, not easier):
Adam at 1e-4 for every group, 12 epochs, cosine. SGD at 1e-2 (the evidence run's recipe)
stayed at the uniform loss on these 4 x 240 frames (2 ln 5 = 3.219; after 10 epochs
train/val loss 3.167 / 3.217, val kappa 0.11 / 0.09, accuracy below chance); Adam reached
val loss 3.16 and kappa 0.27 / 0.34 (t / r).
"""

from __future__ import annotations

import logging
from pathlib import Path

import yaml

from slamperf.atomic import write_text
from slamperf.cli import main as slamperf
from slamperf.train.train import train

ROOT = Path(__file__).resolve().parents[1] / "results" / "bench" / "latency_model"
SEQUENCES = ("00", "01", "02", "03")
FRAMES = 240
VAL_SEQUENCE = "03"
log = logging.getLogger(__name__)


def _cli(*argv: str) -> None:
    code = slamperf(list(argv))
    if code != 0:
        raise RuntimeError(f"slamperf {' '.join(argv)} exited {code}")


def labelled_world(root: Path = ROOT) -> Path:
    """Synthetic sequences with ORB-SLAM3 labels -> the label table (built once)."""
    world, voc, table = root / "world", root / "voc.txt", root / "labels.parquet"
    if not world.is_dir():
        _cli("synth", "--out", str(world), "--sequences", str(len(SEQUENCES)),
             "--frames", str(FRAMES), "--seed", "0", "--workers", "2")  # fmt: skip
    if not voc.is_file():
        _cli("slam", "vocabulary", "--out", str(voc), "--k", "8", "--levels", "3",
             "--max-images", "120", "--images", str(world / "sequences/00/image_0"),
             str(world / "sequences/01/image_0"))  # fmt: skip
    runs = []
    for seq in SEQUENCES:
        run = root / "runs" / f"orbslam3-{seq}"
        if not run.is_dir():
            _cli("slam", "run", "--backend", "orbslam3", "--sequence",
                 str(world / "sequences" / seq), "--vocabulary", str(voc), "--out", str(run))  # fmt: skip
        runs += ["--run", f"{seq}={run}"]
    if not table.is_file():
        labels = root / "labels.yaml"
        split = {"kind": "sequence", "val_sequences": [VAL_SEQUENCE]}
        write_text(labels, yaml.safe_dump({"labels": {"classes": 5, "split": split}}))
        _cli("label", "build", "--root", str(world), *runs, "--config", str(labels),
             "--out", str(table))  # fmt: skip
    return table


def train_config(table: Path, epochs: int = 12) -> dict:
    """The default model (AlexNet, default input size and K) trained briefly on CPU."""
    return {
        "train": {
            "table": str(table),
            "epochs": epochs,
            "batch_size": 32,
            "device": "cpu",
            "threads": 2,
            "seed": 0,
            "model": {"arch": "alexnet", "pretrained": False},
            "freeze": {"schedule": "all"},
            "optimizer": {"name": "adam", "weight_decay": 0.0},
            "lrs": {"new": 1e-4, "classifier": 1e-4, "conv5": 1e-4, "conv": 1e-4},
            "augment": {"brightness": 0.1, "contrast": 0.1},
            "scheduler": {"name": "cosine"},
        }
    }


def trained_run(root: Path = ROOT) -> tuple[Path, Path]:
    """(training run directory, label table), trained once; resumes an interrupted run."""
    table = labelled_world(root)
    run = root / "train"
    train(train_config(table), run, resume=True)
    return run, table


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    print(trained_run())
