"""Dry run of the paper DAG (configs/kitti.yaml, 11 sequences, 18-point grid) on a fake root.

Target: every job listed in under 5 s. Measured as wall and CPU time of
``snakemake -n --configfile configs/kitti.yaml --config kitti_root=FAKE``, against the same
machine's cost of a trivial snakemake start (``snakemake --version``) run alongside, so the
ratio says how much the DAG itself adds on a loaded or slow machine.
"""

from __future__ import annotations

import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_result  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SNAKEMAKE = Path(sys.executable).with_name("snakemake")


def _fake_root(root: Path) -> Path:
    for i in range(11):
        seq = root / "sequences" / f"{i:02d}"
        for sub in ("image_0", "image_1", "velodyne"):
            (seq / sub).mkdir(parents=True)
        (seq / "calib.txt").touch()
        (seq / "times.txt").touch()
        (root / "poses").mkdir(exist_ok=True)
        (root / "poses" / f"{i:02d}.txt").touch()
    return root


def _timed(cmd: list[str]) -> tuple[float, float]:
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    subprocess.run(cmd, cwd=REPO, check=True, capture_output=True)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        root = _fake_root(Path(tmp) / "kitti")
        dry = [str(SNAKEMAKE), "--nolock", "-n", "--configfile", "configs/kitti.yaml",
               "--config", f"kitti_root={root}"]  # fmt: skip
        base_wall, base_cpu = _timed([str(SNAKEMAKE), "--version"])
        wall, cpu = _timed(dry)
    write_result(
        "workflow_dryrun",
        {
            "paper_dry_run_wall_s": round(wall, 2),
            "paper_dry_run_cpu_s": round(cpu, 2),
            "snakemake_start_wall_s": round(base_wall, 2),
            "ratio_wall_vs_start": round(wall / base_wall, 2),
            "target_wall_s": 5.0,
        },
    )


if __name__ == "__main__":
    main()
