"""What the Snakemake DAG needs to know at parse time, computed from the study config.

Kept here (not in ``workflow/rules/common.smk``) so it is plain, tested Python: the study
config validated with the section schemas (``kitti_root`` given on the command line folded
into ``data``), the KITTI root checked for the sequences asked for (file names only, no
image is opened), and the grid expanded to find which label tables the training points
need. A point trains on the labels of its primary SLAM backend (the first of
``slam.backends``; a grid axis ``slam.backends: [[orbslam3], [kiss-icp]]`` varies it) with
its ``labels.split``; other ``labels`` keys cannot vary inside a grid, since one label
table per backend carries the RPE and classes.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from slamperf.config import load_study
from slamperf.errors import ConfigError, KittiFormatError, WorkflowError
from slamperf.grid.expand import GridPoint, GridSpec, expand_grid, load_spec, table_path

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

    @property
    def grid_dir(self) -> Path:
        return RESULTS / "grid" / self.study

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
    points = expand_grid(grid_spec(config, source), config, source, tables_dir=tables_dir)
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
    return Plan(study, root, sequences, backends, points, tables)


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


#: Figures of ``slamperf figures`` by the experiment group whose runs they need.
FIGURES_BY_GROUP = {"exp1": ("fig2",), "exp2": ("fig3", "fig4"), "exp3": ("fig5", "fig6")}


def figures_for(points: list[GridPoint]) -> list[str]:
    """The figures the grid's runs can feed (by their ``experiment_group`` tags)."""
    groups = {p.tags.get("experiment_group") for p in points}
    return [f for g, figs in FIGURES_BY_GROUP.items() if g in groups for f in figs]


def figures_args(config: Mapping[str, Any], points: list[GridPoint]) -> str:
    """``slamperf figures`` flags: the figures the grid feeds, on one split.

    When the grid trains on several splits (random 80/20 and sequence-held-out), the figures
    show the runs of the study's own ``labels.split.kind``; the results table has them all.
    """
    args = []
    figures = figures_for(points)
    if figures:
        args.append("--only " + " ".join(figures))
    kinds = {p.config["labels"]["split"]["kind"] for p in points}
    if len(kinds) > 1:
        args.append(f"--where slamperf.split={config['labels']['split']['kind']}")
    return " ".join(args)
