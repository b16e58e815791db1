"""``slamperf synth``: write synthetic KITTI-format sequences (see :mod:`slamperf.synth.writer`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from slamperf.synth.rig import LidarModel, Resolution
from slamperf.synth.writer import Preset, SynthSpec, parse_enum, synthesize


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``synth`` subcommand."""
    p = subparsers.add_parser(
        "synth",
        help="generate synthetic KITTI-odometry-format sequences",
        description=(
            "Render stereo images, velodyne scans, calibration, times and ground truth of a "
            "procedural street in the KITTI odometry layout, with per-frame conditions "
            "(fog, blur, blank walls, lidar corridors, …) in sequences/XX/conditions.csv."
        ),
    )
    p.add_argument("--out", type=Path, required=True, help="output root (sequences/, poses/)")
    p.add_argument("--sequences", type=int, help="number of sequences (preset default: 3 / 11)")
    p.add_argument("--frames", type=int, help="frames per sequence (preset / trajectory default)")
    p.add_argument("--seed", type=int, default=0, help="seed of everything random (default 0)")
    p.add_argument(
        "--resolution", default="half", help="half (620×188, default) or full (1241×376)"
    )
    p.add_argument("--trajectory", type=Path, help="KITTI poses file every sequence follows")
    p.add_argument(
        "--preset",
        default="demo",
        help="demo (default), kitti-like, or clean (the demo's street, no conditions)",
    )
    p.add_argument(
        "--poses-dir",
        type=Path,
        help="KITTI ground-truth folder (XX.txt) the kitti-like preset follows when present",
    )
    p.add_argument(
        "--lidar-azimuth-step",
        type=float,
        default=LidarModel.azimuth_step_deg,
        help="lidar azimuth step in degrees (default 0.4, decimated; KITTI's HDL-64E: 0.09)",
    )
    p.add_argument(
        "--workers",
        type=int,
        help="processes rendering frames (default: one per available core, at most 8; "
        "the output does not depend on it)",
    )
    p.add_argument("--preview", action="store_true", help="also write preview/XX.png sheets")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Turn the parsed arguments into a :class:`SynthSpec` and synthesise."""
    spec = SynthSpec(
        sequences=args.sequences,
        frames=args.frames,
        seed=args.seed,
        resolution=parse_enum(Resolution, args.resolution, "--resolution"),
        preset=parse_enum(Preset, args.preset, "--preset"),
        trajectory=args.trajectory,
        poses_dir=args.poses_dir,
        azimuth_step_deg=args.lidar_azimuth_step,
    )
    done = synthesize(
        args.out, spec, preview=args.preview, progress=not args.no_progress, workers=args.workers
    )
    for seq_dir in done:
        print(seq_dir)
    return 0
