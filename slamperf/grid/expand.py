"""Expand a grid (a shared cartesian product plus named hypotheses) into resolved configs.

A grid file looks like::

    product:                 # shared by every hypothesis
      labels.split: [random, sequence]
    hypotheses:
      - name: classification
        product: {train.freeze: [new-only, +conv5], train.loss: [ce, emd2]}
      - name: regression
        set: {train.loss: mse, train.freeze: +conv5}

Keys are dotted paths into the study config. Each hypothesis contributes the product of
the shared axes and its own axes, with its ``set`` values applied on top; a hypothesis
value wins over a shared one for the same key. Without ``hypotheses`` the shared product
alone is one hypothesis named ``default``. Two points that resolve to the same config are
refused: they would train the same model twice under one id.

The id of a point is the hash of its resolved config without the sections that do not
change what is trained (``grid``, ``resources``, ``mlflow``, ``figures``, ``monitor``), so
adding a point, moving a job to a bigger node, pointing at another store, drawing other
figures or monitoring the trained models keeps every other id and its finished result.
"""

from __future__ import annotations

import copy
import itertools
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from slamperf.config import canonical_json, config_hash, load_config, load_study, plain_copy
from slamperf.errors import ConfigError, WorkflowError

#: Sections of a study config that say how/where to run, not what to train.
NON_IDENTITY_SECTIONS: tuple[str, ...] = ("grid", "resources", "mlflow", "figures", "monitor")

DEFAULT_HYPOTHESIS = "default"


@dataclass(frozen=True)
class Hypothesis:
    """One named set of overrides: fixed values plus its own product axes."""

    name: str
    set: Mapping[str, Any] = field(default_factory=dict)
    product: Mapping[str, list[Any]] = field(default_factory=dict)
    tags: Mapping[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class GridSpec:
    """A parsed grid: shared product axes and the hypotheses that extend them."""

    product: Mapping[str, list[Any]]
    hypotheses: tuple[Hypothesis, ...]

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str = "grid") -> GridSpec:
        """Build from an already schema-validated mapping (``grid.schema.json#/$defs/spec``)."""
        product = dict(data.get("product") or {})
        raw = data.get("hypotheses") or [{"name": DEFAULT_HYPOTHESIS}]
        hypotheses = tuple(
            Hypothesis(
                h["name"],
                dict(h.get("set") or {}),
                dict(h.get("product") or {}),
                dict(h.get("tags") or {}),
            )
            for h in raw
        )
        names = [h.name for h in hypotheses]
        dupes = sorted({n for n in names if names.count(n) > 1})
        if dupes:
            raise WorkflowError(f"{source}: hypotheses: duplicate name(s) {dupes}")
        for key, values in product.items():
            if not values:
                raise WorkflowError(f"{source}: product.{key}: empty list of values")
        return cls(product, hypotheses)


@dataclass(frozen=True)
class GridPoint:
    """One configuration of the grid: what was overridden and the resolved config."""

    index: int
    id: str
    hypothesis: str
    overrides: Mapping[str, Any]
    config: Mapping[str, Any]
    tags: Mapping[str, str] = field(default_factory=dict)


def set_dotted(config: dict[str, Any], key: str, value: Any, source: str = "grid") -> None:
    """Set ``config[a][b][c] = value`` for ``key = "a.b.c"``, creating missing mappings.

    Refuses to descend into a non-mapping (``train.lr.x`` where ``train.lr`` is a number):
    that is a typo in the grid, not a new section.
    """
    parts = key.split(".")
    node: Any = config
    for depth, part in enumerate(parts[:-1]):
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            prefix = ".".join(parts[: depth + 1])
            raise WorkflowError(
                f"{source}: key {key!r}: {prefix!r} is a {type(child).__name__}, not a mapping"
            )
        node = child
    node[parts[-1]] = copy.deepcopy(value)


def identity(config: Mapping[str, Any]) -> dict[str, Any]:
    """The part of a resolved config that defines what is trained (hashed into the id)."""
    return {k: v for k, v in config.items() if k not in NON_IDENTITY_SECTIONS}


def _validated(
    config: dict[str, Any], where: str, cache: dict[tuple[str, str], Any]
) -> dict[str, Any]:
    """The point's config checked against the study schemas (a grid key may be a typo).

    Each distinct section value is validated once per grid (``cache``): an 18-point grid
    has a handful of distinct ``train`` and ``labels`` sections, and a schema check costs
    far more than a dictionary lookup (this runs at snakemake parse time).
    """
    keys = {name: (name, canonical_json(value)) for name, value in config.items()}
    todo = {name: config[name] for name, key in keys.items() if key not in cache}
    if todo:
        try:
            checked = load_study(todo)
        except ConfigError as err:
            raise ConfigError(str(err).replace("<mapping>", where, 1)) from err
        for name, value in checked.items():
            cache[keys[name]] = value
    return {name: plain_copy(cache[key]) for name, key in keys.items()}


#: Keys added after studies had run, with the value that means "as before": a config that
#: leaves them there is hashed without them, so existing studies' point ids do not change.
LATER_KEYS: dict[tuple[str, str], Any] = {("slam", "repeats"): 1, ("labels", "aggregate"): "first"}


def point_id(config: Mapping[str, Any]) -> str:
    """A grid point's id: the hash of its resolved config (without the run sections).

    Hashed with ``train.K`` = ``labels.classes``, as the train section spelled the class
    count before it had one name, and without the :data:`LATER_KEYS` left at their old
    meaning, so the runs of existing studies keep their ids.
    """
    hashed = dict(config)
    if "train" in hashed and "labels" in hashed:
        hashed["train"] = {**hashed["train"], "K": hashed["labels"]["classes"]}
    for (section, key), before in LATER_KEYS.items():
        if isinstance(hashed.get(section), Mapping) and hashed[section].get(key, before) == before:
            hashed[section] = {k: v for k, v in hashed[section].items() if k != key}
    return config_hash(hashed)


def touched_copy(config: Mapping[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """``config`` with a copy of each top-level section a dotted key of ``overrides`` goes
    into, the other sections shared (they are only read until :func:`_validated` copies
    them out of its cache); copying the whole base config for every point was a third of
    expanding a large grid."""
    out = dict(config)
    for section in {key.split(".", 1)[0] for key in overrides}:
        if section in out:
            out[section] = plain_copy(out[section])
    return out


def _product(axes: Mapping[str, list[Any]]) -> list[dict[str, Any]]:
    keys = list(axes)
    return [dict(zip(keys, combo, strict=True)) for combo in itertools.product(*axes.values())]


def split_id(config: Mapping[str, Any]) -> str:
    """``split-<hash>`` of a resolved config's ``labels.split``: names its re-split table."""
    return f"split-{config_hash(dict(config['labels']['split']))}"


def table_path(tables_dir: str | Path, config: Mapping[str, Any]) -> str:
    """``TABLES/<primary backend>/split-<hash>/table.parquet`` of a resolved config.

    The primary backend is the first of ``slam.backends``: the SLAM system whose errors
    are the labels. One table per (backend, split) among the points of a grid.
    """
    try:
        backend = config["slam"]["backends"][0]
        split = split_id(config)
    except (KeyError, IndexError, TypeError) as err:
        raise WorkflowError(
            f"label table of a grid point: needs slam.backends and labels.split ({err!r} missing)"
        ) from None
    return str(Path(tables_dir) / backend / split / "table.parquet")


def expand_grid(
    spec: GridSpec,
    base: Mapping[str, Any],
    source: str = "grid",
    tables_dir: str | Path | None = None,
) -> list[GridPoint]:
    """Resolve every point of ``spec`` against ``base``; refuse duplicate configurations.

    Points are numbered 0..N-1 in hypothesis order, then product order (last axis fastest);
    that index is the SLURM array task id. With ``tables_dir``, each point's ``train.table``
    is set to :func:`table_path`, so a grid axis over ``labels.split.*`` (random 80/20 vs
    sequence-held-out) or ``slam.backends`` trains on the matching table.
    """
    base_row = identity(base)
    points: list[GridPoint] = []
    seen: dict[str, GridPoint] = {}
    cache: dict[tuple[str, str], Any] = {}
    for hyp in spec.hypotheses:
        for shared in _product(spec.product):
            for own in _product(hyp.product):
                overrides = {**shared, **own, **hyp.set}
                config = touched_copy(base_row, overrides)
                for key, value in overrides.items():
                    set_dotted(config, key, value, source)
                config = _validated(config, f"{source}: point {len(points)} ({hyp.name})", cache)
                if tables_dir is not None:
                    config.setdefault("train", {})["table"] = table_path(tables_dir, config)
                id_ = point_id(config)
                point = GridPoint(len(points), id_, hyp.name, overrides, config, hyp.tags)
                if id_ in seen:
                    other = seen[id_]
                    raise WorkflowError(
                        f"{source}: duplicate configuration: point {point.index} "
                        f"({hyp.name} {overrides}) resolves to the same config as point "
                        f"{other.index} ({other.hypothesis} {dict(other.overrides)}), id {id_}"
                    )
                seen[id_] = point
                points.append(point)
    return points


def load_spec(path: str | Path) -> GridSpec:
    """Read and validate a grid file (``grid.schema.json#/$defs/spec``)."""
    path = Path(path)
    return GridSpec.from_dict(load_config(path, "grid", pointer="/$defs/spec"), str(path))


def grid_spec(config: Mapping[str, Any], source: str = "config") -> GridSpec:
    """The study's grid: its ``grid.file``, else the inline product/hypotheses.

    The one place that chooses between them: ``grid expand`` and the workflow planner
    both call it.
    """
    section = config.get("grid") or {}
    if "file" in section:
        return load_spec(section["file"])
    return GridSpec.from_dict(section, f"{source}: grid")
