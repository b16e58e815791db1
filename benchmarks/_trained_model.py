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

The lidar model (``--lidar``, ``trained_lidar_run``) needs labels a range image can
explain: trained on ORB-SLAM3's labels of the camera world above it learned next to nothing
(val kappa 0.04 / 0.11, near-uniform outputs), because that world has no lidar conditions
and ORB-SLAM3 fails on what cameras see. So it gets its own world, the size of
``configs/evidence-lidar.yaml`` (3 x 400 frames, room for a lidar corridor in each
sequence; seed 1, so not that study's world), KISS-ICP labels, sequence 02 held out, and
the camera recipe less the photometric augmentation at the default 64x1024 range image, in
``results/bench/latency_model/kiss-icp/`` (``world/``, ``runs/``, ``labels.parquet``,
``train/``):

    slamperf synth (3 x 400, seed 1) -> slamperf slam run --backend kiss-icp (each)
    -> slamperf label build (02 held out) -> train (input lidar, 4 epochs)

``--lidar mobilenet_v3_small`` trains the same recipe with that backbone on the same world
and labels, into ``train-mobilenet_v3_small/`` (``trained_lidar_run(arch=...)``).

Built once on 2026-12-20 in 41 min on the 2 shared cores under nice 19 at load 5-18 (synth
6 min, KISS-ICP ~1 min a sequence, epochs 4-21 min): val kappa 0.25 / 0.08 (t / r; hand
features 0.27 / 0.14), its translation outputs still near-ties (docs/benchmarks.md).
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

import yaml

from slamperf.atomic import write_text
from slamperf.cli import main as slamperf
from slamperf.train.train import train

ROOT = Path(__file__).resolve().parents[1] / "results" / "bench" / "latency_model"
SEQUENCES = ("00", "01", "02", "03")
FRAMES = 240
VAL_SEQUENCE = "03"
#: The lidar model's world: its own seed, and sequences long enough for a lidar corridor
#: each (configs/evidence-lidar.yaml's size), labelled by KISS-ICP, whose error the
#: corridors cause and a range image shows.
LIDAR_ROOT = ROOT / "kiss-icp"
LIDAR_SEQUENCES = ("00", "01", "02")
LIDAR_FRAMES = 400
LIDAR_SEED = 1
LIDAR_VAL_SEQUENCE = "02"
LIDAR_EPOCHS = 4
log = logging.getLogger(__name__)


def _cli(*argv: str) -> None:
    code = slamperf(list(argv))
    if code != 0:
        raise RuntimeError(f"slamperf {' '.join(argv)} exited {code}")


def _synth(world: Path, sequences: int, frames: int, seed: int) -> None:
    if not world.is_dir():
        _cli("synth", "--out", str(world), "--sequences", str(sequences),
             "--frames", str(frames), "--seed", str(seed), "--workers", "2")  # fmt: skip


def _label_table(root: Path, world: Path, runs: list[str], val_sequence: str) -> Path:
    """``label build`` of ``runs`` (``--run SEQ=DIR`` flags), ``val_sequence`` held out."""
    table = root / "labels.parquet"
    if not table.is_file():
        labels = root / "labels.yaml"
        split = {"kind": "sequence", "val_sequences": [val_sequence]}
        write_text(labels, yaml.safe_dump({"labels": {"classes": 5, "split": split}}))
        _cli("label", "build", "--root", str(world), *runs, "--config", str(labels),
             "--out", str(table))  # fmt: skip
    return table


def labelled_world(root: Path = ROOT) -> Path:
    """Synthetic sequences with ORB-SLAM3 labels -> the label table (built once)."""
    world, voc = root / "world", root / "voc.txt"
    _synth(world, len(SEQUENCES), FRAMES, seed=0)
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
    return _label_table(root, world, runs, VAL_SEQUENCE)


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


def lidar_labelled_world(root: Path = LIDAR_ROOT) -> Path:
    """Synthetic sequences with lidar corridors and KISS-ICP labels -> the label table."""
    world = root / "world"
    _synth(world, len(LIDAR_SEQUENCES), LIDAR_FRAMES, seed=LIDAR_SEED)
    runs = []
    for seq in LIDAR_SEQUENCES:
        run = root / "runs" / f"kiss-icp-{seq}"
        if not run.is_dir():
            _cli("slam", "run", "--backend", "kiss-icp", "--runtime", "native", "--sequence",
                 str(world / "sequences" / seq), "--out", str(run))  # fmt: skip
        runs += ["--run", f"{seq}={run}"]
    return _label_table(root, world, runs, LIDAR_VAL_SEQUENCE)


def lidar_train_config(table: Path, epochs: int = LIDAR_EPOCHS, arch: str = "alexnet") -> dict:
    """A lidar model (``arch``, AlexNet by default, on the default 64x1024 range image) on
    CPU, with the camera model's recipe less its photometric augmentation."""
    config = train_config(table, epochs=epochs)
    config["train"]["model"]["input"] = "lidar"
    config["train"]["model"]["arch"] = arch
    del config["train"]["augment"]  # brightness/contrast: camera images only
    return config


def trained_lidar_run(root: Path = LIDAR_ROOT, arch: str = "alexnet") -> tuple[Path, Path]:
    """(lidar training run directory, label table), trained once; resumes an interrupted run.

    AlexNet's run is ``train/`` (its name before the backbone was choosable), another
    backbone's ``train-<arch>/``, all on the same world and labels.
    """
    table = lidar_labelled_world(root)
    run = root / ("train" if arch == "alexnet" else f"train-{arch}")
    train(lidar_train_config(table, arch=arch), run, resume=True)
    return run, table


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    # --lidar [ARCH]: the lidar model (AlexNet unless ARCH is given); nothing: the camera one
    args = sys.argv[1:]
    print(trained_lidar_run(arch=(args[1:] or ["alexnet"])[0]) if args[:1] == ["--lidar"]
          else trained_run())  # fmt: skip
