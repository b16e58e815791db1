"""``slamperf mlflow init|serve|merge|launch`` and ``slamperf figures``.

``--tracking-uri`` defaults to ``$MLFLOW_TRACKING_URI`` or the SQLite store
``results/mlflow/mlflow.db`` under the current directory (``--uri`` and
``--backend-store-uri``, the spellings before, are refused with a hint: see
:mod:`slamperf.flags`).
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from slamperf.errors import TrackingError
from slamperf.flags import add_tracking_uri
from slamperf.tracking.needs import FINAL, FigureKind


def _default_uri() -> str:
    from slamperf.tracking.store import default_uri

    return os.environ.get("MLFLOW_TRACKING_URI") or default_uri()


def _init(args: argparse.Namespace) -> int:
    from slamperf.tracking.store import init_store

    info = init_store(args.tracking_uri or _default_uri(), args.experiment, args.artifact_location)
    print(info.experiment_id)  # alone on stdout, so a launcher can capture it
    return 0


def _serve(args: argparse.Namespace) -> int:
    from slamperf.tracking.serve import ServerSpec, serve

    spec = ServerSpec(
        backend_uri=args.tracking_uri or _default_uri(),
        artifacts=Path(args.artifacts),
        host=args.host,
        port=args.port,
        workers=args.workers,
        ui_only=args.ui,
    )
    return serve(spec)


def _merge(args: argparse.Namespace) -> int:
    from slamperf.tracking.merge import merge

    report = merge(args.sources, args.into)
    print(
        f"merged into {args.into}: {report.copied} runs copied ({report.redone} redone), "
        f"{report.skipped} already present, {report.models} models; "
        f"experiments: {', '.join(sorted(report.experiments)) or 'none'}"
    )
    return 0


def _launch(args: argparse.Namespace) -> int:
    from slamperf.config import read_yaml
    from slamperf.tracking.runs import start_launch_run

    grid = read_yaml(args.grid_file)
    tags = dict(tag.split("=", 1) for tag in args.tag)
    handle = start_launch_run(
        args.tracking_uri or _default_uri(), args.experiment_id, grid, name=args.name, tags=tags
    )
    print(handle.run_id)
    return 0


def _summary(args: argparse.Namespace) -> int:
    from slamperf.tracking.summary import write_summary

    parent = None
    if args.grid_done is not None:  # grid submit --summary: names the launch's parent run
        try:
            parent = json.loads(args.grid_done.read_text()).get("parent_run_id")
        except (OSError, ValueError, AttributeError) as err:
            raise TrackingError(f"{args.grid_done}: cannot read the grid's summary: {err}") from err
    print(write_summary(args.study, args.tracking_uri, args.figures, args.out, parent), end="")
    return 0


def _figures(args: argparse.Namespace) -> int:
    from slamperf.tracking.figures import build_figures

    result = build_figures(
        args.tracking_uri or _default_uri(),
        args.experiment,
        Path(args.out),
        split=args.split,
        only=args.only,
        where=dict(tag.split("=", 1) for tag in args.where),
        final=args.final_freeze,
        kind=FigureKind(args.kind),
        noise={b: Path(f) for b, f in (item.split("=", 1) for item in args.noise)},
    )
    for path in result.files:
        print(path)
    return 0


def _tag(text: str) -> str:
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"{text!r}: expected KEY=VALUE")
    return text


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``mlflow`` (with init/serve/merge/launch/summary) and ``figures``."""
    mlflow = subparsers.add_parser(
        "mlflow", help="MLflow store: init, serve, merge, launch, summary"
    )
    sub = mlflow.add_subparsers(dest="mlflow_command", metavar="ACTION", required=True)

    p = sub.add_parser("init", help="create the store and the experiment; print its id")
    add_tracking_uri(p, "tracking URI (sqlite:////abs.db, postgresql://…, http://…)")
    p.add_argument("--experiment", required=True, help="experiment name (one per study)")
    p.add_argument("--artifact-location", help="artifact directory or URI (made absolute)")
    p.set_defaults(func=_init)

    p = sub.add_parser("serve", help="run a tracking server (binds 127.0.0.1 by default)")
    add_tracking_uri(p, "the store: sqlite:////abs.db or postgresql+psycopg://…")
    p.add_argument("--artifacts", required=True, help="artifact directory (shared filesystem)")
    p.add_argument("--host", default="127.0.0.1", help="interface to bind (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=5000, help="port (0 = any free port)")
    p.add_argument("--workers", type=int, default=2, help="server worker processes")
    p.add_argument("--ui", action="store_true", help="run `mlflow ui` (single process)")
    p.set_defaults(func=_serve)

    p = sub.add_parser("merge", help="import per-task stores into one, idempotently")
    p.add_argument("sources", nargs="+", metavar="SRC", help="store URI or .db file")
    p.add_argument("--into", required=True, help="target store URI or .db file")
    p.set_defaults(func=_merge)

    p = sub.add_parser("launch", help="find or create a grid launch's parent run; print its id")
    add_tracking_uri(p, "tracking URI")
    p.add_argument("--experiment-id", required=True, help="from `slamperf mlflow init`")
    p.add_argument("--grid-file", required=True, help="the grid YAML (its hash names the launch)")
    p.add_argument("--name", help="run name of the parent")
    p.add_argument("--tag", action="append", default=[], type=_tag, help="KEY=VALUE tag")
    p.set_defaults(func=_launch)

    p = sub.add_parser("summary", help="write where the store, the UI and the figures are")
    p.add_argument("--study", required=True)
    add_tracking_uri(p, "MLflow tracking URI", required=True)
    p.add_argument("--figures", type=Path, required=True, help="figures folder")
    p.add_argument("--grid-done", type=Path,
                   help="the grid's done.json (grid submit --summary): link its launch's runs")  # fmt: skip
    p.add_argument("--out", type=Path, required=True, help="text file, also printed")
    p.set_defaults(func=_summary)

    p = subparsers.add_parser("figures", help="rebuild the paper's figures from MLflow")
    p.add_argument("--experiment", required=True, help="experiment name")
    p.add_argument("--out", required=True, help="output directory")
    add_tracking_uri(p, "tracking URI")
    p.add_argument("--split", default="val", choices=["train", "val"], help="matrices' split")
    p.add_argument("--only", nargs="+", metavar="FIG", help="subset, e.g. fig2 fig5")
    p.add_argument(
        "--where",
        nargs="+",
        default=[],
        type=_tag,
        metavar="TAG=VALUE",
        help="tags every figure's runs must have, e.g. slamperf.split=random",
    )
    p.add_argument(
        "--final-freeze",
        default=FINAL,
        metavar="SCHEDULE",
        help="freezing schedule of the final configuration (Figures 5-6); default %(default)s",
    )
    p.add_argument(
        "--kind",
        default=FigureKind.PAPER.value,
        choices=[k.value for k in FigureKind],
        help="paper: Figures 2-6; evidence: every model with bootstrap intervals over the runs "
        "and the label-noise ceiling (default %(default)s)",
    )
    p.add_argument(
        "--noise",
        action="append",
        default=[],
        type=_tag,
        metavar="BACKEND=FILE",
        help="with --kind evidence: the label noise report (noise.json) of a SLAM backend no "
        "run trained on; its repeat-vs-repeat ceiling joins the table (repeatable)",
    )
    p.set_defaults(func=_figures)
