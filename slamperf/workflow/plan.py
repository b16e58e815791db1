"""The Snakemake planner: what the DAG needs to know at parse time, from the study config.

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
``slamperf grid expand`` (:func:`plan_study` applies the same override, so both compute the same
point ids); a grid that varies the backend or the input size trains without a cache.
Points that read lidar scans get ``train.lidar_cache`` the same way
(``results/cache/<study>/<backend>/lidar-<rows>x<cols>``, the ``cache_lidar`` rule).
"""

from __future__ import annotations

import json
import shlex
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path
from typing import Any

from slamperf.cache.range_image import RangeImageParams
from slamperf.config import (
    canonical_json,
    read_layers,
    resolve_study,
    write_resolved,
)
from slamperf.errors import ConfigError, KittiFormatError, WorkflowError
from slamperf.grid.expand import (
    GridPoint,
    expand_grid,
    grid_spec,
    point_id,
    set_dotted,
    table_path,
    touched_copy,
)
from slamperf.paths import StudyPaths
from slamperf.slam.backends import check_names, setting
from slamperf.train.config import InputKind

#: Sections the whole DAG needs.
WORKFLOW_SECTIONS = ("study", "data", "slam", "labels", "train")


def resolve_config(
    files: list[str | Path], overrides: Mapping[str, Any]
) -> tuple[dict[str, Any], Path]:
    """The study config of one ``snakemake`` call, checked, and the file every stage reads.

    ``files`` are the ``--configfile``s in order (or the Snakefile's default), ``overrides``
    the ``--config`` values: merged as Snakemake merges them, each file read through
    :func:`slamperf.config.read_yaml` (strict: duplicate keys refused, ``1e-3`` a number),
    so the planner and every stage see the same values. Errors name the file or
    ``--config`` that gave the bad value. Writes ``results/config/<study>.yaml``.
    """
    layers = read_layers(files, overrides)
    config = resolve_study(layers, required=WORKFLOW_SECTIONS)
    path = Path(StudyPaths(config["study"]["name"]).config)
    return config, write_resolved(config, path, layers)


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
    #: ``slam.repeats``: runs per sequence x backend
    repeats: int = 1
    #: ``labels.aggregate``: the label table from the first repeat or the per-frame median
    aggregate: str = "first"
    #: backend → ``slam.runtime`` (its entry where the section maps backends to runtimes)
    runtimes: dict[str, str] = field(default_factory=dict)

    @property
    def image_checks(self) -> dict[str, tuple[str, list[str]]]:
        """Image check file (:meth:`StudyPaths.slam_images`) → (runtime, backends it checks).

        The primary backend's runtime keeps ``images.json``; another runtime of a study that
        maps backends to runtimes gets its own file, checked with that runtime.
        """
        out: dict[str, tuple[str, list[str]]] = {}
        for backend in self.backends:
            runtime = self.runtimes[backend]
            out.setdefault(self.images_file(backend), (runtime, []))[1].append(backend)
        return out

    def images_file(self, backend: str) -> str:
        """The image check ``backend``'s SLAM jobs wait on."""
        runtime = self.runtimes[backend]
        primary = runtime == self.runtimes[self.backends[0]]
        return StudyPaths(self.study).slam_images(None if primary else runtime)

    def slam_runs(self, backend: str, seq: str) -> list[str]:
        """The run directories of one sequence x backend: one, or one per repeat (``r1``…)."""
        out = StudyPaths(self.study)
        if self.repeats == 1:
            return [out.slam_run(backend, seq)]
        return [out.slam_run(backend, seq, k) for k in range(1, self.repeats + 1)]

    def label_runs(self, backend: str) -> list[tuple[str, str]]:
        """(sequence, run directory) pairs the label table is built from, in order.

        ``aggregate: first`` labels from each sequence's first repeat (the paper's way);
        ``median`` gives ``label build`` every repeat, first repeat first.
        """
        take = None if self.aggregate == "median" else 1
        return [(s, run) for s in self.sequences for run in self.slam_runs(backend, s)[:take]]

    @property
    def grid_dir(self) -> Path:
        return Path(StudyPaths(self.study).grid)

    @cached_property
    def _by_id(self) -> dict[str, GridPoint]:
        return {p.id: p for p in self.points}

    def point(self, point_id: str) -> GridPoint:
        """The grid point with id ``point_id``.

        By a dict built once: the rules ask once per job, so a scan of the list made the
        planning of an N-point grid grow as N².
        """
        try:
            return self._by_id[point_id]
        except KeyError:
            raise WorkflowError(f"no grid point has id {point_id}") from None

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


def plan_study(config: Mapping[str, Any], source: str = "config") -> Plan:
    """Check the data and expand the grid of a validated study config."""
    study = config["study"]["name"]
    data = config["data"]
    sequences = [str(s) for s in data["sequences"]]
    if "kitti_root" in data:
        root = str(data["kitti_root"])
        check_kitti_root(root, sequences)
    else:
        root = StudyPaths(study).data
        expected = [f"{i:02d}" for i in range(len(sequences))]
        if sequences != expected:
            raise ConfigError(
                f"{source}: data.sequences: synthetic sequences are numbered {expected}, "
                f"got {sequences}"
            )
    check_names(config["slam"], source)
    tables_dir = Path(StudyPaths(study).labels)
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
        check_names(point.config["slam"], f"{source}: grid point {point.index}")
        for backend in point.config["slam"]["backends"][:1]:
            if backend not in backends:
                backends.append(backend)
        tables.setdefault(table_path(tables_dir, point.config), point)
    return Plan(
        study,
        root,
        sequences,
        backends,
        points,
        tables,
        overrides,
        caches,
        repeats=int(config["slam"]["repeats"]),
        aggregate=str(config["labels"]["aggregate"]),
        runtimes={b: str(setting(config["slam"], "runtime", b)) for b in backends},
    )


def _overridden(point: GridPoint, overrides: Mapping[str, Any], source: str) -> GridPoint:
    """``point`` as ``grid expand --set`` makes it: overrides in its config, id re-hashed.

    Cheaper than expanding the grid again (schema checks dominate parse time); the values
    set here (a cache path) pass the schema and add no defaults, so the result is the same
    (tests/test_workflow.py compares the ids with the manifest ``grid expand`` writes).
    """
    if not overrides:
        return point
    config = touched_copy(point.config, overrides)
    for key, value in overrides.items():
        set_dotted(config, key, value, source)
    return replace(point, id=point_id(config), config=config)


def cache_overrides(
    config: Mapping[str, Any], points: list[GridPoint]
) -> tuple[dict[str, Any], dict[str, tuple[str, str]]]:
    """``{"train.cache": DIR}`` and ``{DIR: (table, HxW)}`` when every point can share one cache.

    One cache per primary backend's label table x input size; the grid's points that read
    stereo images must agree on both (else no override: each point would need its own
    ``train.cache``, which a single ``grid expand --set`` cannot give). Off with
    ``grid.cache: false`` or an explicit ``train.cache`` in the study config. The same for
    the points that read lidar scans (``train.model.input`` lidar or stereo+lidar):
    ``train.lidar_cache`` = ``DIR/<backend>/lidar-<rows>x<cols>`` (the ``cache_lidar`` rule)
    when they share one backend and range image, and that range image keeps the schema's
    projection but for its size (the rule passes only the size).
    """
    if not (config.get("grid") or {}).get("cache", True):
        return {}, {}
    out = StudyPaths(config["study"]["name"])
    overrides: dict[str, Any] = {}
    caches: dict[str, tuple[str, str]] = {}
    inputs = [(p, InputKind(p.config["train"]["model"]["input"])) for p in points]
    combos = {
        (p.config["slam"]["backends"][0], tuple(p.config["train"]["model"]["input_size"]))
        for p, kind in inputs
        if kind.stereo
    }
    if len(combos) == 1 and not config["train"].get("cache"):
        backend, (height, width) = combos.pop()
        size = f"{height}x{width}"
        cache = f"{out.cache}/{backend}/{size}"
        overrides["train.cache"], caches[cache] = cache, (out.label_table(backend), size)
    scans = {
        (p.config["slam"]["backends"][0], canonical_json(p.config["train"]["model"]["range_image"]))
        for p, kind in inputs
        if kind.lidar
    }
    if len(scans) == 1 and not config["train"].get("lidar_cache"):
        backend, text = scans.pop()
        projection = RangeImageParams.from_config(json.loads(text))
        if projection == RangeImageParams.from_config(
            {"rows": projection.rows, "cols": projection.cols}
        ):
            size = f"{projection.rows}x{projection.cols}"
            cache = f"{out.cache}/{backend}/lidar-{size}"
            overrides["train.lidar_cache"] = cache
            caches[cache] = (out.label_table(backend), size)
    return overrides, caches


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
