"""The ``train`` config section as small typed objects.

The section is validated once against ``slamperf/schemas/train.schema.json`` (unknown keys
are errors, defaults filled in), then turned into frozen dataclasses; the training code
never looks at the raw mapping again. A full study config (with a top-level ``train``
key) is accepted too: only its ``train`` section is read here, the other sections belong
to other stages.
"""

from __future__ import annotations

import copy
import enum
import json
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import jsonschema
import yaml

from slamperf.errors import ConfigError


class Arch(enum.StrEnum):
    ALEXNET = "alexnet"
    RESNET18 = "resnet18"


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
    input_size: tuple[int, int]  # (height, width) in pixels


@dataclass(frozen=True)
class LossConfig:
    kind: LossKind
    weight_t: float
    weight_r: float


@dataclass(frozen=True)
class FreezeConfig:
    schedule: str  # a name in slamperf.learn.freezing.SCHEDULES or "gradual"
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
    resolved: Mapping[str, Any]  # the validated section with defaults, for saving


def _schema() -> dict[str, Any]:
    text = resources.files("slamperf").joinpath("schemas/train.schema.json").read_text()
    return json.loads(text)


def _fill_defaults(schema: Mapping[str, Any], value: Any) -> Any:
    """Return a copy of ``value`` with every schema default filled in (objects recursively)."""
    if schema.get("type") != "object" or not isinstance(value, Mapping):
        return copy.deepcopy(value)
    out = {key: copy.deepcopy(v) for key, v in value.items()}
    for key, sub in schema.get("properties", {}).items():
        if key not in out:
            if "default" in sub:
                out[key] = copy.deepcopy(sub["default"])
            elif sub.get("type") == "object":
                out[key] = {}
        if key in out:
            out[key] = _fill_defaults(sub, out[key])
    return out


def resolve_section(config: Mapping[str, Any]) -> dict[str, Any]:
    """Validate the train section (or a study config's ``train`` key); return it with defaults.

    Raises ConfigError naming the offending field path and what the schema expected.
    """
    section = config.get("train", config)
    if section is None:
        section = {}
    if not isinstance(section, Mapping):
        raise ConfigError(f"train: expected a mapping, got {type(section).__name__}")
    schema = _schema()
    validator = jsonschema.Draft202012Validator(schema)
    errors = sorted(validator.iter_errors(dict(section)), key=lambda e: list(e.absolute_path))
    if errors:
        err = errors[0]
        where = "".join(f".{p}" for p in err.absolute_path)
        raise ConfigError(f"train{where}: {err.message}")
    resolved = _fill_defaults(schema, section)
    if "table" not in resolved:
        raise ConfigError("train.table: missing; give the label table (CLI: --table)")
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
    return resolved


def parse_train_config(config: Mapping[str, Any]) -> TrainConfig:
    """Validate and type the train section; see :func:`resolve_section`."""
    r = resolve_section(config)
    m, loss, opt, sch, aug = r["model"], r["loss"], r["optimizer"], r["scheduler"], r["augment"]
    return TrainConfig(
        table=Path(r["table"]),
        K=r["K"],
        fold=r["fold"],
        model=ModelConfig(
            arch=Arch(m["arch"]),
            formulation=Formulation(m["formulation"]),
            pretrained=m["pretrained"],
            weights=Path(m["weights"]) if m["weights"] else None,
            conv1_init=Conv1Init(m["conv1_init"]),
            input_size=(int(m["input_size"][0]), int(m["input_size"][1])),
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
        resolved=r,
    )


def load_yaml(path: str | Path) -> dict[str, Any]:
    """Read a YAML config file into a plain dict (ConfigError on a missing file or bad YAML)."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except FileNotFoundError as err:
        raise ConfigError(f"{path}: config file not found") from err
    except yaml.YAMLError as err:
        raise ConfigError(f"{path}: not valid YAML: {err}") from err
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at top level, got {type(data).__name__}")
    return data
