"""CLI: ``slamperf label rpe|build|noise|plot`` and ``slamperf split`` (thin wrappers, see table.py)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from slamperf.atomic import atomic_path
from slamperf.config import load_config, read_yaml
from slamperf.errors import ConfigError, LabelError
from slamperf.label.labelset import COMPONENTS, LabelConfig
from slamperf.label.plots import plot_label_set
from slamperf.label.rpe import Anchor, label_run, load_run
from slamperf.label.segments import segment_errors
from slamperf.label.table import RunInput, build_table, read_table, resplit_table


def load_label_config(path: str | Path | None) -> LabelConfig:
    """The labels section of a study YAML (``labels:`` key) or a YAML holding only that section."""
    if path is None:
        return LabelConfig()
    data = read_yaml(path)
    section = data.get("labels", {}) if "labels" in data else data
    try:
        return LabelConfig.from_dict(load_config(section, "labels"))
    except ConfigError as err:
        where = f"{path}: labels" if "labels" in data else str(path)
        raise ConfigError(str(err).replace("<mapping>", where)) from err


def _parse_run(text: str) -> RunInput:
    """``SEQ=DIR``, or ``DIR`` whose run.json names its ``sequence``."""
    seq, sep, directory = text.partition("=")
    if sep:
        return RunInput(seq, Path(directory))
    path = Path(text)
    try:
        seq_name = json.loads((path / "run.json").read_text()).get("sequence")
    except (OSError, json.JSONDecodeError, AttributeError) as err:
        raise LabelError(
            f"--run {text}: give SEQ=DIR or a run dir whose run.json has 'sequence' ({err})"
        ) from err
    if not seq_name:
        raise LabelError(f"--run {text}: {path / 'run.json'} has no 'sequence'; give SEQ=DIR")
    return RunInput(str(seq_name), path)


def _print_split(sidecar: dict[str, Any]) -> None:
    for fold in sidecar["split"]["folds"]:
        name = (
            "split"
            if fold["index"] is None
            else f"fold {fold['index']} ({', '.join(fold['held_out'])})"
        )
        frames = ", ".join(f"{part} {n}" for part, n in fold["frames"].items())
        print(f"{name}: {frames}")
        for component, counts in fold["class_counts"].items():
            edges = ", ".join(f"{e:.4g}" for e in fold["edges"][component]["edges"])
            print(f"  {component} edges [{edges}]; class counts {counts}")
        print(f"  leakage: {fold['leakage']['note']}")
    for warning in sidecar["split"]["warnings"]:
        print(f"warning: {warning}")


def cmd_rpe(args: argparse.Namespace) -> int:
    """slamperf label rpe: one trajectory pair → frame,rpe_t,rpe_r CSV + summary."""
    run = load_run(args.gt, args.est, args.status)
    errors = label_run(run, delta=args.delta, anchor=Anchor(args.anchor))
    table = pd.DataFrame({"frame": errors.frames, "rpe_t": errors.rpe_t, "rpe_r": errors.rpe_r})
    with atomic_path(args.out) as tmp:
        table.to_csv(tmp, index=False, float_format="%.9g")
    summary = errors.summary()
    print(
        f"pairs: {errors.n_pairs}, labelled: {summary['count']}, unlabelled: {summary['unlabelled']}"
    )
    for name, unit in (("rpe_t", "m"), ("rpe_r", "deg")):
        s = summary[name]
        print(
            f"{name} ({unit}): mean {s['mean']:.6g}, median {s['median']:.6g}, max {s['max']:.6g}"
        )
    if np.array_equal(run.gt_frames, np.arange(len(run.gt_frames))):
        seg = segment_errors(run.gt_poses, run.dense_estimate(), run.has_estimate())
        print(
            f"KITTI devkit segments (100-800 m, {seg.n_segments}): "
            f"translation {seg.t_err_percent:.4g} %, rotation {seg.r_err_deg_per_m:.4g} deg/m"
        )
    print(f"wrote {args.out}")
    return 0


def _report_written(
    table: pd.DataFrame, sidecar: dict[str, Any], plots: Path | None, out: Path
) -> None:
    """What ``label build`` and ``split`` both print: the split, the plots they drew, the table."""
    _print_split(sidecar)
    if plots:
        for path in plot_label_set(table, sidecar, plots, Path(out).stem):
            print(f"wrote {path}")
    print(f"wrote {out}")


def cmd_build(args: argparse.Namespace) -> int:
    """slamperf label build: sequences root + SLAM runs → dataset table + sidecar."""
    cfg = load_label_config(args.config)
    runs = [_parse_run(text) for text in args.run]
    table, sidecar = build_table(args.root, runs, cfg, args.out)
    print(f"{len(table)} labelled frames from {len(runs)} run(s)")
    _report_written(table, sidecar, args.plots, args.out)
    return 0


def cmd_noise(args: argparse.Namespace) -> int:
    """slamperf label noise: repeated SLAM runs → per-frame dispersion and agreement."""
    from slamperf.label.noise import label_noise, noise_table_path, plot_noise

    cfg = load_label_config(args.config)
    runs = [_parse_run(text) for text in args.run]
    table, report = label_noise(args.root, runs, cfg, args.out)
    for value_col, _ in COMPONENTS:
        pairs = report["all"]["pairwise"][value_col]
        figures = ", ".join(
            f"{name} {pairs[name]['mean']:.4g} [{pairs[name]['min']:.4g}, {pairs[name]['max']:.4g}]"
            for name in ("agreement", "qwk", "spearman")
            if pairs[name]["mean"] is not None
        )
        print(f"{value_col}: repeat vs repeat {figures}")
    if report["deterministic"]:
        print(f"deterministic: {report['repeats']} repeats gave identical labels (noise 0)")
    if args.plots:
        for path in plot_noise(table, args.root, args.plots, Path(args.out).stem):
            print(f"wrote {path}")
    print(f"wrote {noise_table_path(args.out)}")
    print(f"wrote {args.out}")
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    """slamperf label plot: figures of an existing table."""
    table, sidecar = read_table(args.table)
    for path in plot_label_set(table, sidecar, args.out, Path(args.table).stem):
        print(f"wrote {path}")
    return 0


def cmd_split(args: argparse.Namespace) -> int:
    """slamperf split: re-split an existing table under another label config."""
    cfg = load_label_config(args.config)
    table, sidecar = resplit_table(args.table, cfg, args.out)
    _report_written(table, sidecar, args.plots, args.out)
    return 0


def _add_runs(parser: argparse.ArgumentParser, run_help: str) -> None:
    """``--root``, ``--run [SEQ=]DIR`` (repeatable) and ``--config``: build's and noise's inputs."""
    parser.add_argument(
        "--root", type=Path, required=True, help="ROOT with sequences/XX and poses/XX.txt"
    )
    parser.add_argument(
        "--run",
        action="append",
        required=True,
        metavar="[SEQ=]DIR",
        help=f"{run_help}; repeatable; SEQ= may be left out when run.json names it",
    )
    parser.add_argument(
        "--config", type=Path, help="YAML with a labels section (default: defaults)"
    )


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``label`` (rpe, build, noise, plot) and ``split``."""
    label = subparsers.add_parser("label", help="per-frame RPE labels and the dataset table")
    sub = label.add_subparsers(dest="label_command", metavar="ACTION", required=True)

    rpe = sub.add_parser("rpe", help="per-frame RPE of one trajectory against ground truth")
    rpe.add_argument("gt", type=Path, help="ground-truth poses (KITTI, 12 or 13 columns)")
    rpe.add_argument("est", type=Path, help="estimated poses (KITTI, 12 or 13 columns)")
    rpe.add_argument("--status", type=Path, help="the run's status.csv (lost/reinitialised frames)")
    rpe.add_argument("--delta", type=int, default=1, help="pair step in frames (default 1)")
    rpe.add_argument(
        "--anchor",
        choices=[a.value for a in Anchor],
        default=Anchor.START.value,
        help="start: pair (i, i+delta) labels frame i (default); end: frame i+delta",
    )
    rpe.add_argument("--out", type=Path, required=True, help="CSV: frame,rpe_t,rpe_r")
    rpe.set_defaults(func=cmd_rpe)

    build = sub.add_parser("build", help="sequences + SLAM runs → dataset table (+ sidecar JSON)")
    _add_runs(build, "SLAM run dir of one sequence (several with labels.aggregate: median)")
    build.add_argument("--out", type=Path, required=True, help="TABLE.parquet or TABLE.csv")
    build.add_argument("--plots", type=Path, help="also write figures into this directory")
    build.set_defaults(func=cmd_build)

    noise = sub.add_parser("noise", help="label noise across repeated SLAM runs (JSON + parquet)")
    _add_runs(noise, "one repeat's run dir (every sequence the same number of repeats)")
    noise.add_argument("--out", type=Path, required=True, help="NOISE.json (NOISE.parquet beside)")
    noise.add_argument("--plots", type=Path, help="also write NOISE_noise.png/.pdf here")
    noise.set_defaults(func=cmd_noise)

    plot = sub.add_parser("plot", help="figures (PNG+PDF) of an existing table")
    plot.add_argument("table", type=Path)
    plot.add_argument("--out", type=Path, required=True, help="output directory")
    plot.set_defaults(func=cmd_plot)

    split = subparsers.add_parser("split", help="re-split an existing label table")
    split.add_argument("table", type=Path, help="existing TABLE.parquet|csv with its sidecar")
    split.add_argument("--config", type=Path, required=True, help="YAML with a labels section")
    split.add_argument("--out", type=Path, required=True, help="new TABLE.parquet or TABLE.csv")
    split.add_argument("--plots", type=Path, help="also write figures into this directory")
    split.set_defaults(func=cmd_split)
