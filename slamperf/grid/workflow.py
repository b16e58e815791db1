"""What the Snakemake DAG needs to know at parse time, computed from the study config.

Kept here (not in ``workflow/rules/common.smk``) so it is plain, tested Python: the study
config validated with the section schemas (``kitti_root`` given on the command line folded
into ``data``), the KITTI root checked for the sequences asked for (file names only, no
image is opened), and the grid expanded to find which label tables the training points
need. A point trains on the labels of its primary SLAM backend (the first of
``slam.backends``; a grid axis ``slam.backends: [[orbslam3], [kiss-icp]]`` varies it) with
its ``labels.split``; other ``labels`` keys cannot vary inside a grid, since one label
table per backend carries the RPE and classes.

Preprocessing cache (``grid.cache``, on by default): one cache per primary backend's label
table x model input size (``results/cache/<study>/<backend>/<H>x<W>``, built by the
``cache`` rule); the re-split tables hold the same frames and images, so it serves every
split. The workflow sets ``train.cache`` for every point by one override given to
``slamperf grid expand`` (:func:`plan` applies the same override, so both compute the same
point ids); a grid that varies the backend or the input size trains without a cache.
"""

from __future__ import annotations

import copy
import json
import shlex
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from slamperf.config import config_hash, load_study
from slamperf.errors import ConfigError, KittiFormatError, WorkflowError
from slamperf.grid.expand import (
    GridPoint,
    GridSpec,
    expand_grid,
    load_spec,
    set_dotted,
    table_path,
)
from slamperf.tracking.needs import FIGURE_NEEDS, FREEZE_TAG

#: Folder names below ``results/``: fixed paths, one per stage.
RESULTS = Path("results")


#: Sections the whole DAG needs.
WORKFLOW_SECTIONS = ("study", "data", "slam", "labels", "train")


def study_config(
    raw: Mapping[str, Any], source: str = "config", required: tuple[str, ...] = WORKFLOW_SECTIONS
) -> dict[str, Any]:
    """Validate a study config; a top-level ``kitti_root`` (from ``--config``) goes to data."""
    data = copy.deepcopy(dict(raw))
    root = data.pop("kitti_root", None)
    if root is not None:
        data.setdefault("data", {})["kitti_root"] = str(root)
    try:
        return load_study(data, required=required)
    except ConfigError as err:
        raise ConfigError(str(err).replace("<mapping>", source)) from err


def check_kitti_root(root: str | Path, sequences: list[str], need_poses: bool = True) -> None:
    """Refuse a KITTI root without the sequences asked for (names files; reads none)."""
    root = Path(root)
    if not (root / "sequences").is_dir():
        raise KittiFormatError(f"{root}: no sequences/ folder; expected a KITTI odometry root")
    problems = []
    for seq in sequences:
        folder = root / "sequences" / seq
        needed = [folder / "calib.txt", folder / "times.txt", folder / "image_0"]
        if need_poses:
            needed.append(root / "poses" / f"{seq}.txt")
        problems += [str(p) for p in needed if not p.exists()]
    if problems:
        raise KittiFormatError(
            f"{root}: {len(problems)} missing path(s) for sequences {sequences}: "
            + ", ".join(problems[:6])
            + (" …" if len(problems) > 6 else "")
        )


def grid_spec(config: Mapping[str, Any], source: str = "config") -> GridSpec:
    """The study's grid: its ``grid.file`` or the inline product/hypotheses."""
    section = config.get("grid") or {}
    if "file" in section:
        return load_spec(section["file"])
    return GridSpec.from_dict(section, f"{source}: grid")


@dataclass(frozen=True)
class Plan:
    """Everything the rules expand over."""

    study: str
    root: str
    sequences: list[str]
    backends: list[str]
    points: list[GridPoint]
    tables: dict[str, GridPoint]
    #: dotted key -> value given to ``slamperf grid expand --set`` (and applied to ``points``)
    overrides: dict[str, Any] = field(default_factory=dict)
    #: cache directory -> (label table it caches, ``HxW``)
    caches: dict[str, tuple[str, str]] = field(default_factory=dict)

    @property
    def grid_dir(self) -> Path:
        return RESULTS / "grid" / self.study

    def point(self, point_id: str) -> GridPoint:
        """The grid point with id ``point_id``."""
        for p in self.points:
            if p.id == point_id:
                return p
        raise WorkflowError(f"no grid point has id {point_id}")

    def set_flags(self) -> str:
        """``--set KEY=VALUE`` flags of :attr:`overrides` for ``slamperf grid expand``."""
        return " ".join(
            shlex.quote(f"--set={key}={json.dumps(value)}") for key, value in self.overrides.items()
        )

    def table_config(self, table: str) -> str:
        """Resolved config (written by grid expand) of a point that trains on ``table``."""
        if table not in self.tables:
            raise WorkflowError(f"no grid point trains on {table}")
        return str(self.grid_dir / "configs" / f"{self.tables[table].id}.yaml")


def plan(config: Mapping[str, Any], source: str = "config") -> Plan:
    """Check the data and expand the grid of a validated study config."""
    study = config["study"]["name"]
    data = config["data"]
    sequences = [str(s) for s in data["sequences"]]
    if "kitti_root" in data:
        root = str(data["kitti_root"])
        check_kitti_root(root, sequences)
    else:
        root = str(RESULTS / "data" / study)
        expected = [f"{i:02d}" for i in range(len(sequences))]
        if sequences != expected:
            raise ConfigError(
                f"{source}: data.sequences: synthetic sequences are numbered {expected}, "
                f"got {sequences}"
            )
    tables_dir = RESULTS / "labels" / study
    spec = grid_spec(config, source)
    points = expand_grid(spec, config, source, tables_dir=tables_dir)
    overrides, caches = cache_overrides(config, points)
    points = [_overridden(p, overrides, source) for p in points]
    base_labels = {k: v for k, v in config["labels"].items() if k != "split"}
    backends = list(config["slam"]["backends"])
    tables: dict[str, GridPoint] = {}
    for point in points:
        labels = {k: v for k, v in point.config["labels"].items() if k != "split"}
        if labels != base_labels:
            raise WorkflowError(
                f"{source}: grid point {point.index} ({point.hypothesis}) changes labels keys "
                f"other than labels.split ({dict(point.overrides)}); one label table per "
                "backend holds the RPE and classes, so vary only labels.split.*"
            )
        for backend in point.config["slam"]["backends"][:1]:
            if backend not in backends:
                backends.append(backend)
        tables.setdefault(table_path(tables_dir, point.config), point)
    return Plan(study, root, sequences, backends, points, tables, overrides, caches)


def _overridden(point: GridPoint, overrides: Mapping[str, Any], source: str) -> GridPoint:
    """``point`` as ``grid expand --set`` makes it: overrides in its config, id re-hashed.

    Cheaper than expanding the grid again (schema checks dominate parse time); the values
    set here (a cache path) pass the schema and add no defaults, so the result is the same
    (tests/test_workflow.py compares the ids with the manifest ``grid expand`` writes).
    """
    if not overrides:
        return point
    config = copy.deepcopy(dict(point.config))
    for key, value in overrides.items():
        set_dotted(config, key, value, source)
    return replace(point, id=config_hash(config), config=config)


def cache_overrides(
    config: Mapping[str, Any], points: list[GridPoint]
) -> tuple[dict[str, Any], dict[str, tuple[str, str]]]:
    """``{"train.cache": DIR}`` and ``{DIR: (table, HxW)}`` when every point can share one cache.

    One cache per primary backend's label table x input size; the grid's points must agree
    on both (else no override: each point would need its own ``train.cache``, which a single
    ``grid expand --set`` cannot give). Off with ``grid.cache: false`` or an explicit
    ``train.cache`` in the study config.
    """
    if not (config.get("grid") or {}).get("cache", True) or config["train"].get("cache"):
        return {}, {}
    combos = {
        (p.config["slam"]["backends"][0], tuple(p.config["train"]["model"]["input_size"]))
        for p in points
    }
    if len(combos) != 1:
        return {}, {}
    (backend, (height, width)), study = combos.pop(), config["study"]["name"]
    size = f"{height}x{width}"
    cache = str(RESULTS / "cache" / study / backend / size)
    table = str(RESULTS / "labels" / study / backend / "table.parquet")
    return {"train.cache": cache}, {cache: (table, size)}


#: What a rule asks for when the config's resources section does not say.
FALLBACK_RESOURCES = {"mem_mb": 2000, "runtime": 60, "cpus_per_task": 1, "gpus": 0}
#: Values that grow with each retry (a job killed for memory or time gets more next time).
SCALED = ("mem_mb", "runtime")


def rule_resources(config: Mapping[str, Any], group: str) -> dict[str, int]:
    """First-attempt resources of a rule group: fallback < ``default`` < ``<group>``."""
    section = config.get("resources") or {}
    return {**FALLBACK_RESOURCES, **(section.get("default") or {}), **(section.get(group) or {})}


def scaled(value: int, scale: float, attempt: int) -> int:
    """``value * scale**(attempt-1)``, rounded up: attempt 1 gets exactly ``value``."""
    return int(-(-value * scale ** (attempt - 1) // 1))


def synth_args(config: Mapping[str, Any]) -> str:
    """``slamperf synth`` flags from the data section (one sequence per data.sequences)."""
    synth = config["data"]["synth"]
    args = [f"--sequences {len(config['data']['sequences'])}", f"--seed {config['study']['seed']}"]
    for key, value in synth.items():
        args.append(f"--{key.replace('_', '-')} {value}")
    return " ".join(args)


def slam_args(config: Mapping[str, Any], backend: str) -> str:
    """``slamperf slam run`` flags from the slam section (runtime, image, limits, options)."""
    slam = config["slam"]
    args = [
        f"--runtime {slam['runtime']}",
        f"--timeout {slam['timeout_s']}",
        f"--cpus {slam['cpus']}",
        f"--memory {slam['memory']}" if slam["memory"] else "--memory ''",
        f"--user {slam['user']}",
        f"--min-coverage {slam['min_coverage']}",
        f"--seed {config['study']['seed']}",
    ]
    if backend in (slam.get("image") or {}):
        args.append(f"--image {slam['image'][backend]}")
    for key, value in (slam.get(backend) or {}).items():
        if key in ("vocabulary", "trajectory"):
            args.append(f"--{key} {value}")
        elif isinstance(value, str | int | float | bool):
            args.append(f"--option {key}={value}")
    return " ".join(args)


def point_tags(point: GridPoint) -> dict[str, str]:
    """The MLflow tags the grid task gives this point's run (slamperf.grid.task.run_tags)."""
    from slamperf.grid.manifest import ManifestRow
    from slamperf.grid.task import run_tags

    row = ManifestRow(point.index, point.id, point.hypothesis, Path(), Path(),
                      dict(point.overrides), dict(point.tags))  # fmt: skip
    return run_tags(row, point.config)


def figure_where(config: Mapping[str, Any], points: list[GridPoint]) -> dict[str, str]:
    """Tags every figure's runs must also have: the study's split when the grid has several."""
    kinds = {p.config["labels"]["split"]["kind"] for p in points}
    return {"slamperf.split": config["labels"]["split"]["kind"]} if len(kinds) > 1 else {}


def figures_for(points: list[GridPoint], where: Mapping[str, str] | None = None) -> list[str]:
    """The figures the grid's runs can feed, selected as ``slamperf figures`` selects runs.

    Refuses a grid whose runs would make a figure ambiguous (two runs for a one-run figure,
    or two runs of one freezing configuration in the loss curves): ``slamperf figures``
    would fail on it after the whole grid has trained.
    """
    where = dict(where or {})
    tagged = [(p, point_tags(p)) for p in points]
    names = []
    for name, need in FIGURE_NEEDS.items():
        clash = {k: v for k, v in need.fixed.items() if where.get(k, v) != v}
        if clash:
            raise WorkflowError(f"{name}: figure tags {clash} contradict the selection {where}")
        wanted = {**need.default, **where, **need.fixed}
        hits = [(p, t) for p, t in tagged if all(t.get(k) == v for k, v in wanted.items())]
        slots = [None] * len(hits) if need.one else [t.get(FREEZE_TAG) for _, t in hits]
        if len(slots) != len(set(slots)):
            points_ = ", ".join(f"{p.index} ({p.hypothesis})" for p, _ in hits)
            raise WorkflowError(
                f"{name}: grid points {points_} all match {wanted}; the figure needs one run "
                f"{'in all' if need.one else 'per slamperf.freeze'} — tag them apart"
            )
        if hits:
            names.append(name)
    return names


def figures_args(config: Mapping[str, Any], points: list[GridPoint]) -> str:
    """``slamperf figures`` flags: the figures the grid feeds, on one split.

    When the grid trains on several splits (random 80/20 and sequence-held-out), the figures
    show the runs of the study's own ``labels.split.kind``; the results table has them all.
    """
    where = figure_where(config, points)
    figures = figures_for(points, where)
    if not figures:
        raise WorkflowError(
            "the grid feeds none of the paper's figures (slamperf.tracking.figures); "
            f"it needs runs tagged as in {FIGURE_NEEDS}"
        )
    args = ["--only " + " ".join(figures)]
    args += [f"--where {key}={value}" for key, value in where.items()]
    return " ".join(args)
