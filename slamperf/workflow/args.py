"""Each stage's command-line flags as the rules pass them, from the validated study config.

One function per stage whose flags come from config values (``synth``, ``slam run``,
``figures``); the rules in ``workflow/rules/`` put them in their ``params``. Tested in
tests/test_workflow.py and tests/test_figures.py against the real commands.
"""

from __future__ import annotations

import shlex
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from slamperf.errors import WorkflowError
from slamperf.grid.expand import GridPoint
from slamperf.paths import StudyPaths
from slamperf.slam.backends import PER_BACKEND, setting
from slamperf.tracking.needs import FIGURE_NEEDS, FINAL, FREEZE_TAG, FigureKind, figure_needs


def synth_args(config: Mapping[str, Any]) -> str:
    """``slamperf synth`` flags from the data section (one sequence per data.sequences)."""
    synth = config["data"]["synth"]
    args = [f"--sequences {len(config['data']['sequences'])}", f"--seed {config['study']['seed']}"]
    for key, value in synth.items():
        args.append(f"--{key.replace('_', '-')} {value}")
    return " ".join(args)


def slam_args(config: Mapping[str, Any], backend: str, repeat: int | None = None) -> str:
    """``slamperf slam run`` flags from the slam section (runtime, image, limits, options).

    Runtime, timeout, CPU and memory limits and minimum coverage are the backend's own where
    the section maps backends to them (:data:`~slamperf.slam.backends.PER_BACKEND`).

    ``repeat`` k (1-based, ``slam.repeats`` > 1) runs with seed ``study.seed + k - 1`` and says
    which repeat it is; None (one run per sequence) gives the flags of before repeats existed,
    so Snakemake sees unchanged params and does not rerun finished runs.
    """
    slam = config["slam"]
    seed = config["study"]["seed"] + (repeat or 1) - 1
    mine = {key: setting(slam, key, backend) for key in PER_BACKEND}
    args = [
        f"--runtime {mine['runtime']}",
        f"--timeout {mine['timeout_s']}",
        f"--cpus {mine['cpus']}",
        f"--memory {mine['memory']}" if mine["memory"] else "--memory ''",
        f"--user {slam['user']}",
        f"--min-coverage {mine['min_coverage']}",
        f"--seed {seed}",
    ]
    if repeat is not None:
        args.append(f"--repeat {repeat}")
    if backend in (slam.get("image") or {}):
        args.append(f"--image {slam['image'][backend]}")
    return " ".join(args + backend_flags(config, backend))


def images_args(config: Mapping[str, Any], backends: list[str]) -> str:
    """``slamperf slam images`` flags of ``slam.image`` for ``backends`` (those of one runtime):
    the images the study names; a backend's default image is found when its first job runs."""
    images = config["slam"].get("image") or {}
    return " ".join(f"--image {b}={i}" for b, i in images.items() if b in backends)


def backend_flags(config: Mapping[str, Any], backend: str) -> list[str]:
    """The backend's own options (``slam.<backend>``) as ``slam run`` and ``monitor`` take them."""
    flags = []
    for key, value in (config["slam"].get(backend) or {}).items():
        if key in ("vocabulary", "trajectory"):
            flags.append(f"--{key} {value}")
        elif isinstance(value, str | int | float | bool):
            flags.append(f"--option {key}={value}")
    return flags


def point_tags(point: GridPoint) -> dict[str, str]:
    """The MLflow tags the grid-point training gives this point's run (slamperf.train.task.run_tags)."""
    from slamperf.grid.manifest import ManifestRow
    from slamperf.train.task import run_tags

    row = ManifestRow(
        point.index,
        point.id,
        point.hypothesis,
        Path(),
        Path(),
        dict(point.overrides),
        dict(point.tags),
    )
    return run_tags(row, point.config)


def figure_where(config: Mapping[str, Any], points: list[GridPoint]) -> dict[str, str]:
    """Tags every figure's runs must also have: the study's split when the grid has several."""
    kinds = {p.config["labels"]["split"]["kind"] for p in points}
    return {"slamperf.split": config["labels"]["split"]["kind"]} if len(kinds) > 1 else {}


def final_freeze(points: list[GridPoint]) -> str:
    """Freezing schedule of the grid's final configuration (Figures 5-6).

    The paper's ``+conv5`` when a point trains it; else the one schedule every point shares
    (a study without pretrained weights trains ``all``); else ``+conv5`` all the same.
    """
    schedules = {p.config["train"]["freeze"]["schedule"] for p in points}
    if FINAL in schedules or len(schedules) != 1:
        return FINAL
    return schedules.pop()


def figures_for(
    points: list[GridPoint], where: Mapping[str, str] | None = None, final: str = FINAL
) -> list[str]:
    """The figures the grid's runs can feed, selected as ``slamperf figures`` selects runs.

    Refuses a grid whose runs would make a figure ambiguous (two runs for a one-run figure,
    or two runs of one freezing configuration in the loss curves): ``slamperf figures``
    would fail on it after the whole grid has trained.
    """
    where = dict(where or {})
    tagged = [(p, point_tags(p)) for p in points]
    names = []
    for name, need in figure_needs(final).items():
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


def evidence_noise(config: Mapping[str, Any], points: list[GridPoint]) -> dict[str, str]:
    """Backend → label noise report of each of ``slam.backends`` no point trains on, for the
    evidence table (``figures.kind: evidence``, ``slam.repeats`` > 1): no run logs their
    ceiling, so ``slamperf figures --noise`` reads it from the report; else empty."""
    if figure_kind(config) is not FigureKind.EVIDENCE or config["slam"]["repeats"] < 2:
        return {}
    trained = {p.config["slam"]["backends"][0] for p in points}
    out = StudyPaths(config["study"]["name"])
    return {b: out.label_noise(b) for b in config["slam"]["backends"] if b not in trained}


def figure_kind(config: Mapping[str, Any]) -> FigureKind:
    """``figures.kind`` of the study (the schema's default, the paper's, when absent)."""
    return FigureKind((config.get("figures") or {}).get("kind", FigureKind.PAPER.value))


def monitor_points(
    config: Mapping[str, Any], points: list[GridPoint]
) -> dict[str, tuple[str, str]]:
    """Point id -> (primary backend, held-out sequence) of every point ``slamperf monitor``
    runs for: none unless ``monitor.enabled``; only points whose split holds a sequence out
    (the first test sequence, else the first val sequence)."""
    if not (config.get("monitor") or {}).get("enabled"):
        return {}
    found = {}
    for point in points:
        split = point.config["labels"].get("split") or {}
        held = list(split.get("test_sequences") or []) or list(split.get("val_sequences") or [])
        if split.get("kind") == "sequence" and held:
            found[point.id] = (point.config["slam"]["backends"][0], str(held[0]))
    return found


def monitor_args(config: Mapping[str, Any], backend: str) -> str:
    """``slamperf monitor`` flags from the ``monitor`` section (the schema's defaults) and the
    backend's options."""
    section = config.get("monitor") or {}
    args = [f"--rate {section.get('rate', 'stamps')}", f"--head {section.get('head', 't')}"]
    args.append(f"--alarm-prob {section.get('alarm_prob', 0.5)}")
    if "alarm_class" in section:
        args.append(f"--alarm-class {section['alarm_class']}")
    return " ".join(args + backend_flags(config, backend))


def figures_args(config: Mapping[str, Any], points: list[GridPoint]) -> str:
    """``slamperf figures`` flags: the figures the grid feeds, on one split.

    When the grid trains on several splits (random 80/20 and sequence-held-out), the figures
    show the runs of the study's own ``labels.split.kind``; the results table has them all.
    ``figures.kind: evidence``: the evidence figure and table over every point's run, which
    any grid feeds (no run per freezing schedule needed), with the ceilings of the label sets
    no point trains on (:func:`evidence_noise`).
    """
    where = figure_where(config, points)
    if figure_kind(config) is FigureKind.EVIDENCE:
        noise = [f"--noise {b}={path}" for b, path in evidence_noise(config, points).items()]
        return " ".join(
            ["--kind evidence", *(f"--where {k}={v}" for k, v in where.items()), *noise]
        )
    final = final_freeze(points)
    hint = "; a grid of folds x seeds wants figures.kind: evidence"
    try:
        figures = figures_for(points, where, final)
    except WorkflowError as err:
        raise WorkflowError(f"{err}{hint}") from err
    if not figures:
        raise WorkflowError(
            "the grid feeds none of the paper's figures (slamperf.tracking.figures); "
            f"it needs runs tagged as in {FIGURE_NEEDS}{hint}"
        )
    args = ["--only " + " ".join(figures)]
    args += [f"--where {key}={value}" for key, value in where.items()]
    if final != FINAL:
        args.append(f"--final-freeze {shlex.quote(final)}")
    return " ".join(args)
