"""The ``train`` config section as small typed objects.

The section is validated once against ``slamperf/schemas/train.schema.json`` through
:mod:`slamperf.config` (unknown keys are errors, defaults filled in), then turned into frozen dataclasses; the training code
never looks at the raw mapping again. A full study config (with a top-level ``train``
key) is accepted too: only its ``train`` section is read here, the other sections belong
to other stages.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from slamperf.cache.range_image import RangeImageParams
from slamperf.config import load_study
from slamperf.errors import ConfigError


class Arch(enum.StrEnum):
    ALEXNET = "alexnet"
    RESNET18 = "resnet18"
    MOBILENET_V3_SMALL = "mobilenet_v3_small"


#: the smallest image side each backbone's features take: AlexNet's conv1 (11, stride 4,
#: pad 2) and three 3x3 stride-2 max-pools leave a cell only from 63 pixels (below, a
#: traceback deep in training, after the grid launched); ResNet-18's and MobileNetV3-Small's
#: padded layers take any size the schema allows
MIN_SIDE = {Arch.ALEXNET: 63}


class InputKind(enum.StrEnum):
    """What the network sees (``train.model.input``; MLflow tag ``slamperf.input``)."""

    STEREO = "stereo"
    LIDAR = "lidar"
    FUSED = "stereo+lidar"

    @property
    def stereo(self) -> bool:
        return self in (InputKind.STEREO, InputKind.FUSED)

    @property
    def lidar(self) -> bool:
        return self in (InputKind.LIDAR, InputKind.FUSED)

    @property
    def columns(self) -> tuple[str, ...]:
        """The label-table columns of the source files this input reads."""
        return ("image_0", "image_1") * self.stereo + ("velodyne",) * self.lidar


class Formulation(enum.StrEnum):
    CLASSIFICATION = "classification"
    REGRESSION = "regression"


class Conv1Init(enum.StrEnum):
    RANDOM = "random"
    PRETRAINED = "pretrained"


class LossKind(enum.StrEnum):
    CE = "ce"
    EMD2 = "emd2"
    MSE = "mse"


class OptimizerName(enum.StrEnum):
    SGD = "sgd"
    ADAM = "adam"
    ADAMW = "adamw"


class SchedulerName(enum.StrEnum):
    NONE = "none"
    STEP = "step"
    COSINE = "cosine"


class Device(enum.StrEnum):
    CPU = "cpu"
    CUDA = "cuda"
    AUTO = "auto"


@dataclass(frozen=True)
class ModelConfig:
    arch: Arch
    formulation: Formulation
    pretrained: bool
    weights: Path | None
    conv1_init: Conv1Init
    input_size: tuple[int, int]  # (height, width) in pixels of the stereo images
    input: InputKind = InputKind.STEREO
    range_image: RangeImageParams | None = None  # the lidar input's projection


@dataclass(frozen=True)
class LossConfig:
    kind: LossKind
    weight_t: float
    weight_r: float


@dataclass(frozen=True)
class FreezeConfig:
    schedule: str  # a name in slamperf.train.freezing.SCHEDULES or "gradual"
    every: int


@dataclass(frozen=True)
class OptimConfig:
    name: OptimizerName
    momentum: float
    weight_decay: float
    lrs: Mapping[str, float]  # parameter group name -> learning rate
    scheduler: SchedulerName
    step_size: int
    gamma: float


@dataclass(frozen=True)
class AugmentConfig:
    brightness: float  # max additive change, fraction of full scale
    contrast: float  # max relative change of contrast
    gamma: float  # max |log gamma|
    mirror: bool

    @property
    def enabled(self) -> bool:
        return bool(self.brightness or self.contrast or self.gamma or self.mirror)


@dataclass(frozen=True)
class TrainConfig:
    table: Path
    cache: Path | None  # preprocessing cache directory; None: decode PNGs per item
    lidar_cache: Path | None  # lidar cache directory; None: project the scans per item
    K: int
    fold: int | None
    model: ModelConfig
    loss: LossConfig
    freeze: FreezeConfig
    optim: OptimConfig
    augment: AugmentConfig
    batch_size: int
    epochs: int
    seed: int
    device: Device
    amp: bool
    workers: int
    threads: int | None
    baselines: bool
    # what observers and config.resolved.yaml get: the study config as given, its train
    # section validated and with defaults (``{"train": ...}`` when only a section was given)
    resolved: Mapping[str, Any]


def resolve_section(config: Mapping[str, Any]) -> dict[str, Any]:
    """Validate the train section (or a study config's ``train`` key); return it with defaults.

    Validation goes through :func:`slamperf.config.load_study`, so messages name the key
    path (``train.freeze.schedule: ...``) as for every other section. Raises ConfigError.
    """
    section = config.get("train", config)
    if isinstance(section, Mapping):  # a Path is fine too
        paths = {
            k: str(section[k])
            for k in ("table", "cache", "lidar_cache")
            if section.get(k) is not None
        }
        section = {**section, **paths}
    if section is None:
        section = {}
    if not isinstance(section, Mapping):
        raise ConfigError(f"train: expected a mapping, got {type(section).__name__}")
    section = dict(section)
    resolved = load_study({"train": section})["train"]
    if "table" not in resolved:
        raise ConfigError("train.table: missing; give the label table (CLI: --table)")
    resolved["table"] = str(resolved["table"])
    kind, form = resolved["loss"]["kind"], resolved["model"]["formulation"]
    if (kind == LossKind.MSE) != (form == Formulation.REGRESSION):
        raise ConfigError(
            f"train.loss.kind: {kind!r} does not fit model.formulation {form!r} "
            "(mse goes with regression; ce and emd2 with classification)"
        )
    if (
        resolved["model"]["conv1_init"] == Conv1Init.PRETRAINED
        and not resolved["model"]["pretrained"]
    ):
        raise ConfigError(
            "train.model.conv1_init: 'pretrained' needs model.pretrained: true "
            "(conv1 is built from the pretrained RGB filters)"
        )
    _check_sizes(resolved["model"])
    aug = resolved["augment"]
    if resolved["model"]["input"] == InputKind.LIDAR and any(aug.values()):
        raise ConfigError(
            "train.augment: photometric changes of the stereo images; model.input 'lidar' "
            "has none (set every augment key to 0 / false)"
        )
    return resolved


def _check_sizes(model: Mapping[str, Any]) -> None:
    """Refuse an input the backbone cannot take (:data:`MIN_SIDE`), naming the key."""
    minimum = MIN_SIDE.get(Arch(model["arch"]))
    if minimum is None:
        return
    kind = InputKind(model["input"])
    sizes = [("train.model.input_size", list(model["input_size"]))] if kind.stereo else []
    image = model.get("range_image") or {}
    if kind.lidar and image:
        sizes.append(("train.model.range_image", [image["rows"], image["cols"]]))
    for key, size in sizes:
        if min(size) < minimum:
            raise ConfigError(
                f"{key}: {size} is too small for {model['arch']}; each side needs at least "
                f"{minimum} pixels"
            )


def class_count(config: Mapping[str, Any]) -> int:
    """``labels.classes`` of a study config (its schema default for a lone train section)."""
    labels = config.get("labels") if "train" in config else None
    return int(load_study({"labels": labels or {}})["labels"]["classes"])


def parse_train_config(config: Mapping[str, Any]) -> TrainConfig:
    """Validate and type the train section; see :func:`resolve_section`.

    The class count ``K`` is the study's ``labels.classes``: the labels decide it.
    """
    r = resolve_section(config)
    others = {k: v for k, v in config.items() if k != "train"} if "train" in config else {}
    m, loss, opt, sch, aug = r["model"], r["loss"], r["optimizer"], r["scheduler"], r["augment"]
    return TrainConfig(
        table=Path(r["table"]),
        cache=Path(r["cache"]) if r["cache"] else None,
        lidar_cache=Path(r["lidar_cache"]) if r["lidar_cache"] else None,
        K=class_count(config),
        fold=r["fold"],
        model=ModelConfig(
            arch=Arch(m["arch"]),
            formulation=Formulation(m["formulation"]),
            pretrained=m["pretrained"],
            weights=Path(m["weights"]) if m["weights"] else None,
            conv1_init=Conv1Init(m["conv1_init"]),
            input_size=(int(m["input_size"][0]), int(m["input_size"][1])),
            input=InputKind(m["input"]),
            range_image=RangeImageParams.from_config(m["range_image"]),
        ),
        loss=LossConfig(
            kind=LossKind(loss["kind"]),
            weight_t=float(loss["head_weights"]["t"]),
            weight_r=float(loss["head_weights"]["r"]),
        ),
        freeze=FreezeConfig(schedule=r["freeze"]["schedule"], every=r["freeze"]["every"]),
        optim=OptimConfig(
            name=OptimizerName(opt["name"]),
            momentum=float(opt["momentum"]),
            weight_decay=float(opt["weight_decay"]),
            lrs={k: float(v) for k, v in r["lrs"].items()},
            scheduler=SchedulerName(sch["name"]),
            step_size=sch["step_size"],
            gamma=float(sch["gamma"]),
        ),
        augment=AugmentConfig(
            brightness=float(aug["brightness"]),
            contrast=float(aug["contrast"]),
            gamma=float(aug["gamma"]),
            mirror=bool(aug["mirror"]),
        ),
        batch_size=r["batch_size"],
        epochs=r["epochs"],
        seed=r["seed"],
        device=Device(r["device"]),
        amp=r["amp"],
        workers=r["workers"],
        threads=r["threads"],
        baselines=r["baselines"],
        resolved={**others, "train": r},
    )
