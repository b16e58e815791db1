"""``slamperf slam run|vocabulary|backends|images``: thin wrappers over :mod:`slamperf.slam`."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from slamperf import kitti
from slamperf.atomic import write_text
from slamperf.config import parse_value
from slamperf.errors import SlamError
from slamperf.slam.backends import BACKENDS
from slamperf.slam.run import run_slam
from slamperf.slam.runtimes import Limits, Runtime
from slamperf.slam.vocabulary import build_vocabulary, orb_descriptors


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``slam`` and its subcommands."""
    slam = subparsers.add_parser("slam", help="run SLAM systems on KITTI-format sequences")
    sub = slam.add_subparsers(dest="slam_command", metavar="SUBCOMMAND", required=True)

    run = sub.add_parser("run", help="run one backend on one sequence (the run contract)")
    run.add_argument("--backend", required=True, choices=sorted(BACKENDS))
    run.add_argument("--sequence", required=True, type=Path, help="ROOT/sequences/XX")
    run.add_argument("--out", required=True, type=Path, help="run directory to create")
    run.add_argument("--runtime", default=Runtime.NATIVE.value, choices=[r.value for r in Runtime])
    run.add_argument(
        "--image", help="container image (default: the backend's own, else the project's image)"
    )
    run.add_argument("--timeout", type=float, default=Limits.timeout_s, help="seconds")
    run.add_argument("--cpus", type=float, default=Limits.cpus, help="container CPU limit")
    run.add_argument("--memory", default=Limits.memory, help="container memory limit, e.g. 8g")
    run.add_argument("--user", default=Limits.user, help="auto | image | UID:GID")
    run.add_argument("--vocabulary", type=Path, help="orbslam2, orbslam3: DBoW2 text vocabulary")
    run.add_argument("--trajectory", type=Path, help="replay: trajectory file (12/13 columns)")
    run.add_argument(
        "--option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="backend option (YAML value), e.g. voxel_size=0.5; repeatable",
    )
    run.add_argument("--min-coverage", type=float, default=0.5)
    run.add_argument("--seed", type=int, default=0)
    run.add_argument(
        "--repeat", type=int, default=1, help="which repeat of this sequence x backend (1-based)"
    )
    run.set_defaults(func=_run)

    voc = sub.add_parser("vocabulary", help="build a DBoW2 ORB vocabulary from images")
    voc.add_argument("--images", required=True, nargs="+", type=Path, help="folders of PNG images")
    voc.add_argument("--out", required=True, type=Path)
    voc.add_argument("--k", type=int, default=10, help="branching factor")
    voc.add_argument("--levels", type=int, default=3, help="depth L")
    voc.add_argument("--features", type=int, default=1000, help="ORB features per image")
    voc.add_argument("--max-images", type=int, default=200, help="evenly subsample to at most N")
    voc.add_argument("--seed", type=int, default=0)
    voc.set_defaults(func=_vocabulary)

    lst = sub.add_parser("backends", help="list the registered backends")
    lst.set_defaults(func=_backends)

    img = sub.add_parser("images", help="check the SLAM backends' container images exist")
    img.add_argument("--runtime", required=True, choices=[r.value for r in Runtime])
    img.add_argument("--image", action="append", default=[], metavar="BACKEND=IMAGE")
    img.add_argument("--out", type=Path, required=True, help="JSON: backend -> image id / .sif")
    img.set_defaults(func=_images)


def backend_options(args: argparse.Namespace) -> dict[str, Any]:
    """The backend's options from ``--option KEY=VALUE`` (YAML values), ``--vocabulary`` and
    ``--trajectory`` (where the command has them: ``slam run``, ``monitor``)."""
    options: dict[str, Any] = {}
    for item in args.option:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise SlamError(f"--option {item!r}: expected KEY=VALUE")
        options[key] = parse_value(value)
    if getattr(args, "vocabulary", None):
        options["vocabulary"] = str(args.vocabulary)
    if getattr(args, "trajectory", None):
        options["trajectory"] = str(args.trajectory)
    return options


def _run(args: argparse.Namespace) -> int:
    limits = Limits(args.timeout, args.cpus, args.memory, args.user)
    record = run_slam(
        args.backend,
        args.sequence,
        args.out,
        runtime=Runtime(args.runtime),
        image=args.image,
        options=backend_options(args),
        limits=limits,
        min_coverage=args.min_coverage,
        seed=args.seed,
        repeat=args.repeat,
    )
    print(
        f"{args.out}: {record['frames_with_pose']}/{record['frames']} frames with a pose, "
        f"{record['frames_per_s']} frames/s"
    )
    return 0


def _vocabulary(args: argparse.Namespace) -> int:
    paths: list[Path] = []
    for folder in args.images:
        if not folder.is_dir():
            raise SlamError(f"{folder}: not a folder of images")
        paths += sorted(folder.glob("*.png"))
    if not paths:
        raise SlamError(f"{' '.join(map(str, args.images))}: no PNG images found")
    step = max(1, -(-len(paths) // args.max_images))
    images = [kitti.load_image(p) for p in paths[::step]]
    info = build_vocabulary(
        orb_descriptors(images, args.features), args.out, args.k, args.levels, args.seed
    )
    print(f"{info.path}: {info.nodes} nodes, {info.words} words from {len(images)} images")
    return 0


def _backends(args: argparse.Namespace) -> int:
    for name, cls in BACKENDS.items():
        where = "native or container" if cls.native else "container only (--image)"
        print(json.dumps({"name": name, "modality": cls.modality.value, "runs": where}))
    return 0


def _images(args: argparse.Namespace) -> int:
    from slamperf.slam.images import check_images

    images = dict(item.split("=", 1) for item in args.image)
    found = check_images(Runtime(args.runtime), images)
    write_text(args.out, json.dumps(found, indent=2, sort_keys=True) + "\n")
    return 0
