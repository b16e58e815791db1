"""Which flags of each command are input paths, output paths, tracking stores or plain values.

One table, :data:`COMMAND_PATHS`, keyed by the command as typed (``"label rpe"``), read by
:func:`check_command` (called by :func:`slamperf.cli.main` before any command runs) to apply
the output rule of :mod:`slamperf.outputs`. ``tests/test_outputs.py`` walks every parser of
:data:`slamperf.cli.COMMANDS` and fails for a command or flag missing here, so a new command or
flag is covered as soon as it exists.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from slamperf.flags import ENV_TRACKING_URI
from slamperf.outputs import KINDS, Input, Output, check, check_store, store_path
from slamperf.paths import MLFLOW_DB


def _paths(value: Any) -> list[Path]:
    """A flag's value as paths: None, one path or a list of them (URIs other than file:// skip)."""
    if value is None:
        return []
    items = value if isinstance(value, list | tuple) else [value]
    out = []
    for item in items:
        text = str(item)
        if text.startswith("file://"):
            text = text.removeprefix("file://")
        elif "://" in text:
            continue
        out.append(Path(text))
    return out


def _keyed_paths(value: Any) -> list[Path]:
    """``[KEY=]PATH`` (repeated: ``label build --run [SEQ=]DIR``, ``figures --noise
    BACKEND=FILE``) → the paths."""
    return [Path(str(item).partition("=")[2] or str(item)) for item in value or []]


def _sidecar(path: Path) -> Path:
    return path.with_suffix(".json")


def _noise_table(path: Path) -> Path:
    """``label noise``'s per-frame table beside its report (``noise.noise_table_path``)."""
    return path.with_suffix(".parquet")


def _table_and_sidecar(value: Any) -> list[Path]:
    return [p for path in _paths(value) for p in (path, _sidecar(path))]


def _train_config_inputs(args: argparse.Namespace) -> list[Input]:
    """``train --config``: the table and cache its train section names (flags override them)."""
    if not args.config:
        return []
    from slamperf.config import read_yaml
    from slamperf.errors import ConfigError

    try:
        config = read_yaml(args.config)
    except ConfigError:
        return []  # train itself reports the unreadable config, after the flags' own checks
    section = config.get("train", config)
    if not isinstance(section, dict):
        return []  # train itself names what is wrong with the section
    found = []
    for key in ("table", "cache"):
        if getattr(args, key) is None and section.get(key):
            found.append(Input(f"--config {args.config}: train.{key}", Path(section[key])))
    return found


@dataclass(frozen=True)
class Store:
    """A tracking-store flag. ``creates``: the command may create the store (else it must
    exist); ``default``: an unset flag means $MLFLOW_TRACKING_URI or the default store;
    ``env``: an unset flag means this environment variable's URI, when it is set (so a
    failure of the store a task got from its environment is named like a flag's)."""

    creates: bool
    default: bool = False
    env: str | None = None


@dataclass(frozen=True)
class Bound:
    """The range of a numeric flag, checked by the parser (``--timeout -3`` is a usage error)."""

    low: float
    high: float | None = None
    open_low: bool = False  # low < value (else low <= value)

    def describe(self) -> str:
        low = f"> {self.low:g}" if self.open_low else f">= {self.low:g}"
        return low if self.high is None else f"in [{self.low:g}, {self.high:g}]"

    def checked(self, convert: Callable[[str], Any]) -> Callable[[str], Any]:
        """``convert`` (int or float) that also refuses a value outside the range."""

        def parse(text: str) -> Any:
            value = convert(text)  # ValueError: argparse says "invalid int value"
            below = value <= self.low if self.open_low else value < self.low
            if below or (self.high is not None and value > self.high) or value != value:
                raise argparse.ArgumentTypeError(f"{text}: expected a number {self.describe()}")
            return value

        parse.__name__ = convert.__name__  # argparse names the type in its own messages
        return parse


POSITIVE, COUNT, NATURAL = Bound(0, open_low=True), Bound(1), Bound(0)
ELEVATION = Bound(-90, 90)  # degrees


@dataclass(frozen=True)
class Paths:
    """The path flags (argparse dests) of one command and the kinds of its outputs."""

    inputs: dict[str, Callable[[Any], list[Path]]] = field(default_factory=dict)
    outputs: dict[str, str] = field(default_factory=dict)  # dest -> outputs.KINDS name
    stores: dict[str, Store] = field(default_factory=dict)
    values: frozenset[str] = frozenset()
    #: outputs written beside an output flag's path (dest -> (path -> path, kind))
    beside: dict[str, tuple[Callable[[Path], Path], str]] = field(default_factory=dict)
    extra_inputs: Callable[[argparse.Namespace], list[Input]] | None = None
    #: every numeric flag's range (a numeric flag missing here fails tests/test_outputs.py)
    bounds: dict[str, Bound] = field(default_factory=dict)

    @property
    def dests(self) -> set[str]:
        return {*self.inputs, *self.outputs, *self.stores, *self.values}


def _v(names: str) -> frozenset[str]:
    """``"delta anchor"`` -> the dests of a command's plain (non-path) flags."""
    return frozenset(names.split())


_TABLE: dict[str, Callable[[Any], list[Path]]] = {"table": _table_and_sidecar}
_SIDE: dict[str, tuple[Callable[[Path], Path], str]] = {"out": (_sidecar, "label sidecar")}

COMMAND_PATHS: dict[str, Paths] = {
    "synth": Paths(
        {"trajectory": _paths, "poses_dir": _paths},
        {"out": "sequence root"},
        values=_v(
            "sequences frames seed resolution preset lidar_azimuth_step workers preview no_progress"
        ),
        bounds={
            "sequences": COUNT,
            "frames": COUNT,
            "seed": NATURAL,
            "workers": COUNT,
            "lidar_azimuth_step": POSITIVE,
        },
    ),
    "slam run": Paths(
        {"sequence": _paths, "vocabulary": _paths, "trajectory": _paths},
        {"out": "SLAM run"},
        values=_v("backend runtime image timeout cpus memory user option min_coverage seed repeat"),
        bounds={
            "timeout": POSITIVE,
            "cpus": POSITIVE,
            "min_coverage": Bound(0, 1),
            "seed": NATURAL,
            "repeat": COUNT,
        },
    ),
    "slam vocabulary": Paths(
        {"images": _paths},
        {"out": "DBoW2 vocabulary"},
        values=_v("k levels features max_images seed"),
        bounds={
            "k": Bound(2, 20),
            "levels": Bound(1, 10),
            "features": COUNT,
            "max_images": COUNT,
            "seed": NATURAL,
        },
    ),
    "slam backends": Paths(),
    "label rpe": Paths(
        {"gt": _paths, "est": _paths, "status": _paths},
        {"out": "rpe CSV"},
        values=_v("delta anchor"),
        bounds={"delta": COUNT},
    ),
    "label build": Paths(
        {"root": _paths, "run": _keyed_paths, "config": _paths},
        {"out": "label table", "plots": "label plots"},
        beside=_SIDE,
    ),
    "label noise": Paths(
        {"root": _paths, "run": _keyed_paths, "config": _paths},
        {"out": "label noise report", "plots": "label plots"},
        beside={"out": (_noise_table, "label noise table")},
    ),
    "label plot": Paths(_TABLE, {"out": "label plots"}),
    "split": Paths(
        {**_TABLE, "config": _paths}, {"out": "label table", "plots": "label plots"}, beside=_SIDE
    ),
    "cache build": Paths(
        _TABLE,
        {"out": "preprocessing cache"},
        values=_v("size input interpolation fov_up fov_down min_range max_range workers"),
        bounds={
            "workers": COUNT,
            "fov_up": ELEVATION,
            "fov_down": ELEVATION,
            "min_range": NATURAL,
            "max_range": POSITIVE,
        },
    ),
    "train": Paths(
        {"config": _paths, **_TABLE, "cache": _paths, "manifest": _paths},
        {"out": "training run"},
        stores={"tracking_uri": Store(creates=False, env=ENV_TRACKING_URI)},
        values=_v("resume profile_steps index experiment_id parent_run_id"),
        extra_inputs=_train_config_inputs,
        bounds={"profile_steps": COUNT, "index": NATURAL},
    ),
    "evaluate": Paths(
        {"run_dir": _paths, **_TABLE},
        {"out": "evaluation"},
        stores={"tracking_uri": Store(creates=False)},
        values=_v("experiment config_hash run_id"),
    ),
    "weights fetch": Paths(values=_v("arch url sha256 timeout"), bounds={"timeout": POSITIVE}),
    "weights path": Paths(values=_v("arch")),
    "grid expand": Paths(
        {"grid": _paths, "base": _paths, "tables": _paths},
        {"out": "grid manifest"},
        values=_v("runs set"),  # --runs is only recorded in the manifest, not written
    ),
    "grid submit": Paths(
        {"manifest": _paths, "template": _paths},
        {"log_dir": "grid logs", "summary": "grid summary JSON"},
        stores={"tracking_uri": Store(creates=True)},
        values=_v(
            "max_parallel job_name partition account time mem cpus_per_task gpus_per_node sbatch_arg experiment poll_seconds"
        ),
        bounds={"max_parallel": COUNT, "poll_seconds": POSITIVE},
    ),
    # retired names, kept only to answer with the new command's name
    "grid task": Paths(values=_v("rest")),
    "grid images": Paths(values=_v("rest")),
    "grid summary": Paths(values=_v("rest")),
    "slam images": Paths(outputs={"out": "image check JSON"}, values=_v("runtime image")),
    # the URI is only printed (how to open the UI), never opened
    "mlflow summary": Paths(
        {"figures": _paths, "grid_done": _paths},
        {"out": "study summary"},
        values=_v("study tracking_uri"),
    ),
    "grid launch": Paths(
        {"manifest": _paths},
        stores={"tracking_uri": Store(creates=False)},
        values=_v("experiment_id"),
    ),
    "mlflow init": Paths(
        outputs={"artifact_location": "artifact store"},
        stores={"tracking_uri": Store(creates=True, default=True)},
        values=_v("experiment"),
    ),
    "mlflow serve": Paths(
        outputs={"artifacts": "artifact store"},
        stores={"tracking_uri": Store(creates=True, default=True)},
        values=_v("host port workers ui"),
        bounds={"port": Bound(0, 65535), "workers": COUNT},
    ),
    "mlflow merge": Paths(stores={"sources": Store(creates=False), "into": Store(creates=True)}),
    "mlflow launch": Paths(
        {"grid_file": _paths},
        stores={"tracking_uri": Store(creates=False, default=True)},
        values=_v("experiment_id name tag"),
    ),
    "figures": Paths(
        {"noise": _keyed_paths},
        outputs={"out": "figures"},
        stores={"tracking_uri": Store(creates=False, default=True)},
        values=_v("experiment split only where final_freeze kind"),
    ),
    "predict": Paths(
        {"model": _paths, "sequence": _paths, **_TABLE},
        {"out": "prediction table"},
        values=_v("backend precision threads"),
        bounds={"threads": COUNT},
    ),
    "export": Paths(
        {"model": _paths, **_TABLE, "cache": _paths, "lidar_cache": _paths},
        {"out": "model export"},
        values=_v("format precision"),
        beside={"out": (_sidecar, "export summary JSON")},
    ),
    "monitor": Paths(
        {"sequence": _paths, "model": _paths, **_TABLE, "vocabulary": _paths},
        {"out": "monitor run"},
        stores={"tracking_uri": Store(creates=False)},
        values=_v(
            "backend rate head alarm_class alarm_prob precision option experiment config_hash"
            " run_id predictor_nice predictor_realtime"
        ),
        bounds={"alarm_class": COUNT, "alarm_prob": Bound(0, 1), "predictor_nice": Bound(0, 19)},
    ),
}


def leaves(name: str, parser: argparse.ArgumentParser) -> list[tuple[str, argparse.ArgumentParser]]:
    """Every leaf command under ``parser`` (named ``name``), as ``("label rpe", parser)``."""
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        return [(name, parser)]
    return [
        found
        for choice, child in subs[0].choices.items()
        for found in leaves(f"{name} {choice}", child)
    ]


def bound_numbers(name: str, parser: argparse.ArgumentParser) -> None:
    """Give each numeric flag of command ``name`` (a leaf parser) its range check."""
    bounds = COMMAND_PATHS[name].bounds if name in COMMAND_PATHS else {}
    for action in parser._actions:
        if action.dest in bounds and action.type in (int, float):
            action.type = bounds[action.dest].checked(action.type)


def leaf(
    parser: argparse.ArgumentParser, args: argparse.Namespace
) -> tuple[str, argparse.ArgumentParser]:
    """The command as typed (``"label rpe"``) and its parser: the subparsers ``args`` went through."""
    names: list[str] = []
    while True:
        sub = next((a for a in parser._actions if isinstance(a, argparse._SubParsersAction)), None)
        chosen = getattr(args, sub.dest, None) if sub is not None else None
        if sub is None or chosen is None or chosen not in sub.choices:
            return " ".join(names), parser
        names.append(chosen)
        parser = sub.choices[chosen]


def _default_store() -> str:
    """What the tracking commands use without ``--uri`` (as ``tracking.store.default_uri``)."""
    return (
        os.environ.get("MLFLOW_TRACKING_URI") or f"sqlite:///{(Path.cwd() / MLFLOW_DB).resolve()}"
    )


def store_uris(name: str, args: argparse.Namespace) -> list[tuple[str, str]]:
    """(dest, URI) of every tracking store command ``name`` uses, defaults filled in."""
    found = []
    for dest, store in COMMAND_PATHS.get(name, Paths()).stores.items():
        value = getattr(args, dest, None)
        if value is None and store.env:
            value = os.environ.get(store.env) or None
        if value is None and store.default:
            value = _default_store()
        found += [(dest, str(uri)) for uri in _items(value)]
    return found


def _items(value: Any) -> list[Any]:
    return [] if value is None else list(value) if isinstance(value, list | tuple) else [value]


def output_paths(name: str, args: argparse.Namespace) -> list[Path]:
    """The paths ``name`` writes (to name them when a write fails without a file name)."""
    spec = COMMAND_PATHS.get(name, Paths())
    return [p for dest in spec.outputs for p in _paths(getattr(args, dest, None))]


def check_command(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Apply :func:`slamperf.outputs.check` and the store rules to one parsed command."""
    name, sub = leaf(parser, args)
    spec = COMMAND_PATHS[name]
    shown = {
        a.dest: a.option_strings[0] if a.option_strings else a.dest.upper() for a in sub._actions
    }
    inputs = [
        Input(shown[d], p) for d, conv in spec.inputs.items() for p in conv(getattr(args, d, None))
    ]
    if spec.extra_inputs is not None:
        inputs += spec.extra_inputs(args)
    outputs = []
    for dest, kind in spec.outputs.items():
        for path in _paths(getattr(args, dest, None)):
            outputs.append(Output(shown[dest], path, KINDS[kind]))
            if dest in spec.beside:
                derive, beside_kind = spec.beside[dest]
                outputs.append(Output(f"{shown[dest]} (beside)", derive(path), KINDS[beside_kind]))
    uris = store_uris(name, args)
    for dest, uri in uris:
        db = store_path(shown[dest], uri)  # an unknown scheme fails here, before any work
        if db is None:
            continue
        if spec.stores[dest].creates:
            outputs.append(Output(shown[dest], db, KINDS["MLflow SQLite store"]))
        else:
            inputs.append(Input(shown[dest], db))
    check(name, inputs, outputs, vars(args))
    for dest, uri in uris:
        check_store(shown[dest], uri, creates=spec.stores[dest].creates)
