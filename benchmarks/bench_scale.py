"""How the tool's own overhead grows with the study (issue 19): three sizes per stage, a fit.

For each stage, the cost at three sizes and the fitted exponent b of cost = a * size^b
(``numpy.polyfit`` on log-log; b <= 1.1 is the target). Sections (``--only``):

- ``plan``: ``snakemake -n`` of configs/kitti.yaml on a KITTI-layout root the benchmark makes
  (real sequence lengths: times.txt lines and one empty file per frame and sensor), as
  sequences x SLAM systems x grid points grow; against ``snakemake --version`` run alongside.
- ``grid``: ``grid expand`` (expand + write the manifest) and ``grid submit`` of 18 / 1,000 /
  5,000 points (the paper grid + seed replicates over the KITTI study config, every section
  in each point's config as the workflow's ``grid expand`` writes it) on the real SLURM: the
  arrays are really submitted, held (``--hold``) so that nothing runs, then cancelled;
  watching is measured as one poll (sacct + squeue of every array). ``--max-array-size``
  splits as if the cluster's were that (``--submit-sizes`` limits which sizes are
  submitted). Expand and write also as before the linear fixes (``*_before_s``:
  ``copy.deepcopy`` of every point's config, each config file by PyYAML's Python emitter),
  in the same process. Also what one array task spends reading its row of the manifest,
  before (the whole manifest built, as ``train --manifest`` did) and after
  (``read_manifest_row``).
- ``rows``: the grid section's manifest-row reads alone (before: the whole manifest built;
  parsed: the whole CSV parsed, as ``read_manifest_row`` did before its offsets file; after:
  the header and one record), no submission.
- ``mlflow``: stores of 18 x replicates runs (the paper's points; default 36 / 306 / 1,008),
  each with the project's 66 metrics (K=5), params from the resolved configs and the final
  matrices artifact, the first replicate (the runs the figures draw) with all 30 epochs,
  the others with the last epoch only; on SQLite and on PostgreSQL
  (``SLAMPERF_TEST_POSTGRES_URI``, a fresh schema, dropped after): writing them, then the
  results table and the figures (``slamperf.tracking.figures.build_figures``), each also
  through ``search_runs`` as before (``*_before_s``, same process). Metrics go
  in batches of 1,000 (the observer logs one batch per epoch; the store's content is the
  same).
- ``large``: the reading side at 10,000 runs: one store per backend (SQLite, PostgreSQL)
  grown through 108 / 1,008 / 10,080 runs (``--large-replicates``), the first two logged
  through ``MlflowClient`` as ``mlflow`` does (the write time cumulative), the last by
  copying the 1,008 runs 9 times in SQL (``_replicate_runs``: new run ids, MLflow's own
  tables and schema; ``_check_replicas`` reads copies and sources back through
  ``MlflowClient`` and stops the benchmark on any difference), since logging 10,000 runs
  through the client is ~1 h here; at each size the results table and the figures (and, at
  logged sizes, as before through ``search_runs``), and up to 1,008 runs through an
  ``http://`` MLflow server on the same store (``--http-upto``).
- ``merge``: ``slamperf mlflow merge`` of per-task SQLite stores as an array of a grid
  leaves them (``--merge-sizes``, default 18 / 100 / 300: one store and artifact folder per
  task, one run each with all 30 epochs of the project's metrics, its params and tags, a
  parent link to the launch's run in the target) into a copy of the target; also as before
  its one-query-per-run metric read (``*_before_s``: ``get_metric_history`` per metric),
  in the same process.
- ``merge_ways``: the same stores merged into SQLite, into PostgreSQL, and from an
  ``http://`` server of the merged SQLite store (``--http-merge-upto``), no before; each
  merge's wall and CPU seconds (this process; the server's session, its workers included,
  as ``merge_http_server_cpu_s``; PostgreSQL's server is not counted).
- ``merge_http``: the same without PostgreSQL, from ``http://`` at every size.
- ``table``: the results table's own work (compact table, markdown, HTML) on synthetic full
  tables of 300 / 1,000 / 3,000 runs, no store.
- ``labels``: RPE + classes + split per frame on a quarter, half and all of KITTI 00-10.

Run when the machine is quiet; each section prints its figures as it ends. All of it took
~20 min on the shared 2-core VM at load ~15 (the MLflow stores most of it); ``--merge``
adds one section's figures to an earlier ``scale.json``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import resource
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Iterator
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_result  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SNAKEMAKE = Path(sys.executable).with_name("snakemake")
#: KITTI odometry 00-10 frame counts (23,201 in all)
KITTI_LENGTHS = (4541, 1101, 4661, 801, 271, 2761, 1101, 1101, 4071, 1591, 1201)
TARGET_EXPONENT = 1.1


def exponent(sizes: list[float], costs: list[float]) -> float:
    """b of cost = a * size^b, least squares on log-log."""
    slope, _ = np.polyfit(np.log(sizes), np.log(np.maximum(costs, 1e-6)), 1)
    return round(float(slope), 2)


def _cpu_children() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def _cpu_self() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


@contextlib.contextmanager
def timed(into: dict[str, float]) -> Iterator[None]:
    """Wall and CPU seconds (this process and its children) of the block."""
    wall, cpu = time.perf_counter(), _cpu_self() + _cpu_children()
    yield
    into["wall_s"] = round(time.perf_counter() - wall, 3)
    into["cpu_s"] = round(_cpu_self() + _cpu_children() - cpu, 3)


# ---------------------------------------------------------------- plan


def kitti_layout(root: Path, sequences: int) -> Path:
    """Sequences 00.. at their real lengths: times.txt, calib.txt, an empty file per frame."""
    (root / "poses").mkdir(parents=True, exist_ok=True)
    for i, frames in enumerate(KITTI_LENGTHS[:sequences]):
        seq = root / "sequences" / f"{i:02d}"
        for sensor, suffix in (("image_0", "png"), ("image_1", "png"), ("velodyne", "bin")):
            (seq / sensor).mkdir(parents=True, exist_ok=True)
            for frame in range(frames):
                (seq / sensor / f"{frame:06d}.{suffix}").touch()
        (seq / "calib.txt").write_text("P0: 1 0 0 0 0 1 0 0 0 0 1 0\n")
        (seq / "times.txt").write_text("".join(f"{0.1 * f:.6e}\n" for f in range(frames)))
        (root / "poses" / f"{i:02d}.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n" * frames)
    return root


def _paper_grid(points: int) -> dict[str, Any]:
    """The paper grid + seed replicates to ``points``.

    The replicates are the MSE regression with other seeds, which no figure draws: a seed
    axis over the whole paper grid is refused by the planner, as every figure would then
    match several runs (``slamperf.workflow.args.figures_for``).
    """
    grid = yaml.safe_load((REPO / "configs/experiments/paper.yaml").read_text())
    if points > 18:
        regression = next(h for h in grid["hypotheses"] if h["name"] == "regression")
        grid["hypotheses"].append({
            "name": "replicates", "set": regression["set"],
            "product": {"study.seed": list(range(1, (points - 18) // 2 + 1))},
        })  # fmt: skip
    return grid


def _dry_run(tmp: Path, root: Path, sequences: int, backends: list[str], points: int) -> dict:
    """One ``snakemake -n`` of the KITTI study with :func:`_paper_grid` of ``points``."""
    grid = _paper_grid(points)
    grid_file = tmp / f"grid-{points}.yaml"
    grid_file.write_text(yaml.safe_dump(grid))
    extra = tmp / f"extra-{sequences}-{len(backends)}-{points}.yaml"
    data = {"sequences": [f"{i:02d}" for i in range(sequences)]}
    extra.write_text(yaml.safe_dump({"data": data, "slam": {"backends": backends},
                                     "grid": {"file": str(grid_file)}}))  # fmt: skip
    work = tmp / f"work-{sequences}-{len(backends)}-{points}"
    work.mkdir(exist_ok=True)
    cmd = [str(SNAKEMAKE), "-s", str(REPO / "Snakefile"), "-d", str(work), "--nolock", "-n",
           "--configfile", str(REPO / "configs/kitti.yaml"), str(extra),
           "--config", f"kitti_root={root}"]  # fmt: skip
    out: dict[str, Any] = {"sequences": sequences, "systems": len(backends)}
    with timed(out):
        done = subprocess.run(cmd, cwd=work, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"snakemake -n failed:\n{(done.stdout + done.stderr)[-3000:]}")
    total = re.search(r"^total\s+(\d+)", done.stdout + done.stderr, re.MULTILINE)
    out["jobs"] = int(total.group(1)) if total else None
    out["points"] = points
    return out


def bench_plan(tmp: Path) -> dict[str, Any]:
    root = kitti_layout(tmp / "kitti", 11)
    start: dict[str, float] = {}
    with timed(start):
        subprocess.run([str(SNAKEMAKE), "--version"], check=True, capture_output=True)
    sizes = [
        (11, ["orbslam2", "loam"], 18),
        (11, ["orbslam2", "loam", "kiss-icp"], 200),
        (11, ["orbslam2", "loam", "kiss-icp", "orbslam3"], 1000),
    ]
    runs = [_dry_run(tmp, root, s, b, k) for s, b, k in sizes]
    jobs = [r["jobs"] for r in runs]
    points = [r["points"] for r in runs]
    own_cpu = [max(r["cpu_s"] - start["cpu_s"], 1e-3) for r in runs]
    own_wall = [max(r["wall_s"] - start["wall_s"], 1e-3) for r in runs]
    return {
        "snakemake_start": start,
        "runs": runs,
        "exponent_own_cpu_vs_jobs": exponent(jobs, own_cpu),
        "exponent_own_cpu_vs_points": exponent(points, own_cpu),
        "exponent_own_wall_vs_jobs": exponent(jobs, own_wall),
    }


# ---------------------------------------------------------------- grid


def _points(n: int) -> list:
    """:func:`_paper_grid` of ``n`` (about n points) over the KITTI study config, as the
    workflow's ``grid expand`` resolves it (each point's config has every section)."""
    from slamperf.config import read_yaml, study_config
    from slamperf.grid.expand import GridSpec, expand_grid

    config = study_config({**read_yaml(REPO / "configs/kitti.yaml"), "kitti_root": "/x"})
    spec = GridSpec.from_dict(_paper_grid(n))
    return expand_grid(spec, config, tables_dir="results/labels/kitti")


@contextlib.contextmanager
def _before_change() -> Iterator[None]:
    """The grid code as it was before the linear fixes of 19 Dec (evening), in this process:
    every point's config deep-copied by ``copy.deepcopy`` and every config file written
    whole by PyYAML's Python emitter (``yaml.safe_dump``)."""
    import copy

    from slamperf.grid import expand, manifest

    saved = expand.plain_copy, expand.touched_copy, manifest._config_text
    expand.plain_copy = copy.deepcopy
    expand.touched_copy = lambda config, _overrides: copy.deepcopy(dict(config))
    manifest._config_text = lambda config, _sections: yaml.safe_dump(dict(config), sort_keys=False)
    try:
        yield
    finally:
        expand.plain_copy, expand.touched_copy, manifest._config_text = saved


def _row_costs(manifest: Path, n: int) -> dict[str, float]:
    """Seconds one array task spends getting its row: whole manifest built vs one row."""
    from slamperf.grid import manifest as module
    from slamperf.grid.manifest import read_manifest, read_manifest_row

    picks = [0, n // 2, n - 1]
    start = time.perf_counter()
    for i in picks:
        read_manifest(manifest).row(i)
    before = (time.perf_counter() - start) / len(picks)
    saved, module._offset_row = module._offset_row, lambda _path, _index: None
    try:  # read_manifest_row without the offsets file: the whole CSV parsed per task
        start = time.perf_counter()
        for i in picks:
            read_manifest_row(manifest, i)
        parsed = (time.perf_counter() - start) / len(picks)
    finally:
        module._offset_row = saved
    many = sorted({int(i) for i in np.linspace(0, n - 1, 50)})  # sub-millisecond: more picks
    start = time.perf_counter()
    for i in many:
        read_manifest_row(manifest, i)
    after = (time.perf_counter() - start) / len(many)
    return {"task_row_before_s": round(before, 5), "task_row_parsed_s": round(parsed, 5),
            "task_row_after_s": round(after, 5),
            "grid_total_row_reads_before_s": round(before * n, 3),
            "grid_total_row_reads_parsed_s": round(parsed * n, 3),
            "grid_total_row_reads_after_s": round(after * n, 3)}  # fmt: skip


def bench_rows(tmp: Path, sizes: tuple[int, ...]) -> dict[str, Any]:
    """What one array task spends reading its row, without submitting (no SLURM needed)."""
    from slamperf.grid.manifest import write_manifest

    runs = []
    for n in sizes:
        points = _points(n)
        folder = tmp / f"rows-{n}"
        manifest = write_manifest(points, folder / "manifest.csv", folder / "runs")
        runs.append({"points": len(points), **_row_costs(manifest, len(points))})
        print(f"rows {runs[-1]}", flush=True)
    keys = [k for k in runs[0] if k.startswith("grid_total")]
    n = [r["points"] for r in runs]
    return {"runs": runs, **{f"exponent_{k}": exponent(n, [r[k] for r in runs]) for k in keys}}


def _submit_held(manifest: Path, tmp: Path, name: str, limit: int | None = None) -> dict[str, Any]:
    """``submit_grid`` up to the arrays being queued (held), one watch poll, then scancel."""
    from slamperf.errors import WorkflowError
    from slamperf.grid import slurm, submit

    polled: dict[str, Any] = {}

    def one_poll(jobs, _poll):
        submit_end = time.perf_counter()
        start = time.perf_counter()
        for job_id in jobs:  # a call per array, as the watcher polled before
            slurm.array_states(job_id)
            slurm.queued_tasks(job_id)
        polled["poll_before_s"] = round(time.perf_counter() - start, 3)
        start = time.perf_counter()
        slurm.arrays_states(list(jobs))
        slurm.arrays_queued(list(jobs))
        polled["poll_s"] = round(time.perf_counter() - start, 3)
        polled["arrays"] = len(jobs)
        polled["submit_end"] = submit_end
        for job_id in jobs:
            slurm.scancel(job_id)
        return {
            row: slurm.TaskStatus(row, slurm.TaskState.CANCELLED, "0:0", "?")
            for chunk in jobs.values()
            for row in chunk.rows
        }

    partition = os.environ.get("SLURM_PARTITION", "debug")
    options = submit.SubmitOptions(
        log_dir=tmp / "logs", max_parallel=8, job_name=f"bench-{name}",
        sbatch_args=("--hold", f"--partition={partition}", "--mem=100M", "--time=1"),
        max_array_size=limit,
    )  # fmt: skip
    real_watch = submit._watch
    submit._watch = one_poll
    start = time.perf_counter()
    try:
        submit.submit_grid(manifest, options)
    except WorkflowError as err:
        if "submit_end" not in polled:  # refused before the arrays were queued
            return {"submit_error": str(err).splitlines()[0][-160:]}
        # else every task "cancelled": expected
    finally:
        submit._watch = real_watch
    polled["submit_s"] = round(polled.pop("submit_end") - start, 3)
    return polled


def bench_grid(
    tmp: Path,
    sizes: tuple[int, ...],
    submit_sizes: tuple[int, ...] | None = None,
    limit: int | None = None,
) -> dict[str, Any]:
    from slamperf.grid.manifest import write_manifest

    runs = []
    for n in sizes:
        out: dict[str, Any] = {}
        folder = tmp / f"grid-{n}"
        with _before_change():
            start = time.perf_counter()
            points = _points(n)
            out["expand_before_s"] = round(time.perf_counter() - start, 3)
            start = time.perf_counter()
            write_manifest(points, folder / "before" / "manifest.csv", folder / "runs")
            out["write_manifest_before_s"] = round(time.perf_counter() - start, 3)
        start = time.perf_counter()
        points = _points(n)
        out["expand_s"] = round(time.perf_counter() - start, 3)
        out["points"] = n = len(points)
        start = time.perf_counter()
        manifest = write_manifest(points, folder / "manifest.csv", folder / "runs")
        out["write_manifest_s"] = round(time.perf_counter() - start, 3)
        out.update(_row_costs(manifest, n))
        if submit_sizes is None or n in submit_sizes:
            out.update(_submit_held(manifest, folder, str(n), limit))
        if "submit_s" in out:
            out["tool_s"] = round(out["expand_s"] + out["write_manifest_s"] + out["submit_s"], 3)
        runs.append(out)
        print(f"grid {n}: {out}", flush=True)
    fits = {}
    for key in ("expand_s", "write_manifest_s", "submit_s", "tool_s", "expand_before_s",
                "write_manifest_before_s", "grid_total_row_reads_before_s",
                "grid_total_row_reads_after_s"):  # fmt: skip
        have = [r for r in runs if key in r]
        if len(have) > 1:
            fits[f"exponent_{key}"] = exponent([r["points"] for r in have], [r[key] for r in have])
    return {"runs": runs, **fits}


# ---------------------------------------------------------------- mlflow

K = 5
SPLITS = ("train", "val")
HEADS = ("t", "r")
METRICS = (
    "loss", "accuracy", "macro_f1", "kappa", "mae", "spearman",
    *(f"recall_c{k}" for k in range(K)), *(f"precision_c{k}" for k in range(K)),
)  # fmt: skip
EPOCHS = 30


@cache
def _paper_points() -> tuple:
    from slamperf.config import read_yaml, study_config
    from slamperf.grid.expand import expand_grid, grid_spec

    config = study_config({**read_yaml(REPO / "configs/kitti.yaml"), "kitti_root": "/x"})
    return tuple(expand_grid(grid_spec(config), config))


def _final_matrices() -> dict[str, Any]:
    """``matrices/final.json`` as the observer logs it at the end of a run."""
    eye = (np.full((K, K), 0.1) + np.eye(K) * 0.5).tolist()
    return {"epoch": EPOCHS - 1, "matrices": {f"{s}.{h}.{m}": eye for s in SPLITS
                                              for h in HEADS
                                              for m in ("confusion", "aggregated_probs")}}  # fmt: skip


def _log_run(
    client, exp_id: str, point, rep: int, epochs: range | list[int], rng, tmp: Path,
    extra_tags: dict[str, str] | None = None,
) -> str:  # fmt: skip
    """One FINISHED run of grid point ``point`` as its training leaves it: tags, params of
    the resolved config, the project's metrics at ``epochs``, the final matrices."""
    from mlflow.entities import Metric, Param, RunTag

    from slamperf.grid.manifest import ManifestRow
    from slamperf.tracking.observer import FINAL_MATRICES
    from slamperf.tracking.params import config_params
    from slamperf.tracking.runs import KIND_TAG, RunKind
    from slamperf.train.task import run_tags

    row = ManifestRow(point.index, point.id, point.hypothesis, tmp / "c.yaml", tmp, {},
                      dict(point.tags))  # fmt: skip
    tags = {**run_tags(row, point.config), KIND_TAG: RunKind.CONFIG.value,
            "slamperf.replicate": str(rep), **(extra_tags or {})}  # fmt: skip
    run = client.create_run(exp_id, tags=tags, run_name=f"{point.hypothesis}-{point.index}-{rep}")
    run_id = run.info.run_id
    params = [Param(k, v) for k, v in config_params(point.config).items()]
    for i in range(0, len(params), 100):
        client.log_batch(run_id, params=params[i : i + 100])
    now = int(time.time() * 1000)
    values = rng.uniform(0, 1, (EPOCHS, len(SPLITS) * len(HEADS) * len(METRICS) + 2))
    names = [f"{s}.{h}.{m}" for s in SPLITS for h in HEADS for m in METRICS]
    names += [f"{s}.loss" for s in SPLITS]
    metrics = [Metric(n, float(v), now, epoch)
               for epoch in epochs
               for n, v in zip(names, values[epoch], strict=True)]  # fmt: skip
    for i in range(0, len(metrics), 1000):
        client.log_batch(run_id, metrics=metrics[i : i + 1000])
    client.log_text(run_id, json.dumps(_final_matrices()), FINAL_MATRICES)
    client.log_batch(run_id, tags=[RunTag("slamperf.done", "1")])
    client.set_terminated(run_id, "FINISHED")
    return run_id


def _fill_store(uri: str, experiment: str, replicates: int, tmp: Path) -> dict[str, float]:
    """Log 18 x ``replicates`` FINISHED runs as the grid-point training leaves them."""
    from mlflow import MlflowClient

    from slamperf.tracking.store import init_store

    info = init_store(uri, experiment, tmp / "artifacts")
    client = MlflowClient(tracking_uri=info.tracking_uri)
    rng = np.random.default_rng(0)
    spent = [0.0, 0.0]  # replicate 0 (30 epochs), the others (last epoch)
    for rep in range(replicates):
        start = time.perf_counter()
        for point in _paper_points():
            # every epoch for the runs the figures draw, the last one for the rest: the
            # results table reads latest values only (and a full history costs ~1.7 s/run
            # to write here, which would make a 1,000-run store a half-hour job)
            epochs = range(EPOCHS) if rep == 0 else [EPOCHS - 1]
            _log_run(client, info.experiment_id, point, rep, epochs, rng, tmp)
        spent[rep > 0] += time.perf_counter() - start
    light = 18 * (replicates - 1)
    return {
        "write_s": round(sum(spent), 2),
        "write_30_epochs_per_run_ms": round(1000 * spent[0] / 18, 1),
        "write_last_epoch_per_run_ms": round(1000 * spent[1] / light, 1) if light else None,
    }


def _read_side(uri: str, experiment: str, tmp: Path, before: bool = True) -> dict[str, float]:
    from mlflow import MlflowClient

    from slamperf.tracking.figures import build_figures
    from slamperf.tracking.store import experiment_id
    from slamperf.tracking.tables import results_table, write_results_table

    out: dict[str, float] = {}
    client = MlflowClient(tracking_uri=uri)
    exp_id = experiment_id(uri, experiment)
    where = {"slamperf.replicate": "0", "slamperf.split": "random"}
    ways = [("_before", _search_runs_only)] if before else []
    for when, patch in [*ways, ("", contextlib.nullcontext)]:
        with patch():
            start, cpu = time.perf_counter(), time.process_time()
            table = results_table(client, exp_id)
            out[f"table_rows{when}"] = len(table)
            write_results_table(table, tmp / f"results{when}")
            out[f"results_table{when}_s"] = round(time.perf_counter() - start, 3)
            # this process's CPU: the wall time of a nice -n 19 run at load 10 follows the
            # load as much as the store (an exponent 1.26 in wall, 0.92 in CPU, 20 Dec)
            out[f"results_table{when}_cpu_s"] = round(time.process_time() - cpu, 3)
            start = time.perf_counter()
            build_figures(uri, experiment, tmp / f"figures{when}", where=where)
            out[f"figures{when}_s"] = round(time.perf_counter() - start, 3)
    return out


@contextlib.contextmanager
def _search_runs_only() -> Iterator[None]:
    """The tables read every run through ``search_runs`` (params and all), as before 19 Dec
    (evening): ``finished_summaries`` as on a store that is not a database."""
    from slamperf.tracking import select

    saved = select.is_database_uri
    select.is_database_uri = lambda _uri: False
    try:
        yield
    finally:
        select.is_database_uri = saved


def bench_table(sizes: tuple[int, ...] = (300, 1000, 3000)) -> dict[str, Any]:
    """The results table's own work (no store): compact table + markdown + HTML of a full
    table as ``results_table`` returns it, val and test rows per run, baselines included."""
    import pandas as pd

    from slamperf.tracking.tables import ID_COLUMNS, compact_html, compact_markdown, compact_table

    rng = np.random.default_rng(1)
    metrics = [f"{h}.{m}" for h in HEADS for m in ("kappa", "spearman", "accuracy", "mae")]
    metrics += [f"baseline.{b}.{m}" for b in ("majority", "prior") for m in metrics[:4]]
    runs = []
    for n in sizes:
        rows = []
        for i in range(n):
            ident = {"run_id": f"{i:032x}", "run_name": f"run-{i}", "input": "stereo",
                     "slam_backend": "", "experiment_group": "exp",
                     "hypothesis": "h", "freeze": "+conv5", "loss_fn": "ce",
                     "config_hash": f"{i:016x}"}  # fmt: skip
            for split in ("val", "test"):
                values = dict(zip(metrics, rng.uniform(0, 1, len(metrics)), strict=True))
                values.update({k: 0.5 for k in metrics if k.startswith("baseline.")})
                rows.append({**ident, "split": split, **values})
        full = pd.DataFrame(rows)[ID_COLUMNS + sorted(metrics)]
        start = time.perf_counter()
        compact = compact_table(full)
        compact_markdown(compact)
        compact_html(compact)
        runs.append({"runs": n, "compact_s": round(time.perf_counter() - start, 3)})
        print(f"table {runs[-1]}", flush=True)
    return {"runs": runs,
            "exponent": exponent([r["runs"] for r in runs], [r["compact_s"] for r in runs])}  # fmt: skip


@contextlib.contextmanager
def postgres_schema() -> Iterator[str | None]:
    """A fresh schema in the services' PostgreSQL (as tests/test_tracking_concurrency.py)."""
    services = REPO / ".services" / "env"  # written by tests/services/start.sh
    if services.is_file():
        for line in services.read_text().splitlines():
            key, sep, value = line.partition("=")
            if sep and not line.startswith("#"):
                os.environ.setdefault(key.strip(), value.strip())
    uri = os.environ.get("SLAMPERF_TEST_POSTGRES_URI")
    if not uri:
        yield None
        return
    import psycopg

    conninfo = uri.replace("postgresql+psycopg://", "postgresql://", 1)
    schema = f"bench_{uuid.uuid4().hex[:10]}"
    with psycopg.connect(conninfo, autocommit=True) as conn:
        conn.execute(f"CREATE SCHEMA {schema}")
    sep = "&" if "?" in uri else "?"
    try:
        yield f"{uri}{sep}options=-csearch_path%3D{schema}"
    finally:
        with psycopg.connect(conninfo, autocommit=True) as conn:
            conn.execute(f"DROP SCHEMA {schema} CASCADE")


def _store_uri(stack: contextlib.ExitStack, backend: str, folder: Path) -> str | None:
    """A fresh store of ``backend``: a SQLite file in ``folder``, or a PostgreSQL schema
    dropped when ``stack`` closes (``None``, said once, without the services' database)."""
    from slamperf.tracking.store import sqlite_uri

    if backend == "sqlite":
        return sqlite_uri(folder / "mlflow.db")
    uri = stack.enter_context(postgres_schema())
    if uri is None:
        print("no SLAMPERF_TEST_POSTGRES_URI: PostgreSQL skipped", flush=True)
    return uri


def bench_mlflow(tmp: Path, replicates: tuple[int, ...], backends: tuple[str, ...]) -> dict:

    result: dict[str, Any] = {}
    for backend in backends:
        runs = []
        for reps in replicates:
            folder = tmp / f"{backend}-{reps}"
            folder.mkdir()
            with contextlib.ExitStack() as stack:
                uri = _store_uri(stack, backend, folder)
                if uri is None:
                    break
                out = {"runs": 18 * reps, **_fill_store(uri, "scale", reps, folder)}
                out.update(_read_side(uri, "scale", folder))
            runs.append(out)
            print(f"mlflow {backend} {out}", flush=True)
        if len(runs) < 2:
            continue
        n = [r["runs"] for r in runs]
        result[backend] = {
            "runs": runs,
            **{
                f"exponent_{k}": exponent(n, [r[k] for r in runs])
                for k in (
                    "write_s",
                    "results_table_s",
                    "figures_s",
                    "results_table_before_s",
                    "figures_before_s",
                )  # fmt: skip
            },  # fmt: skip
        }
    return result


# ---------------------------------------------------------------- large (10,000 runs)


def _replicate_runs(uri: str, experiment_id: str, copies: int) -> list[tuple[str, str]]:
    """``copies`` more copies of every run of the experiment, by SQL ``INSERT ... SELECT``.

    Each copy is a new run (a new uuid) with every row of the source in MLflow's ``runs``,
    ``tags``, ``params``, ``metrics`` and ``latest_metrics`` tables (named by MLflow's own
    models, ``mlflow.store.tracking.dbmodels``), except its ``slamperf.replicate`` tag
    (source's + k x the replicates already there, so that the figures' selection, replicate
    0, still finds one run a slot) and its name (``mlflow.runName`` too) ending in that
    replicate. Its artifact URI is the source's (the results table reads none; the figures
    read replicate 0's, which are MLflow-written). Why: logging 10,000 runs through the
    client is ~1 h on this VM, and the reading side is what the 10,000-run sizes measure.
    Returns (source, copy) run ids.
    """
    import sqlalchemy as sa
    from mlflow.store.tracking.dbmodels.models import (
        SqlLatestMetric,
        SqlMetric,
        SqlParam,
        SqlRun,
        SqlTag,
    )

    from slamperf.tracking.runs import RUN_NAME_TAG
    from slamperf.tracking.store import database_engine

    engine = database_engine(uri)
    assert engine is not None, uri
    meta = sa.MetaData()
    mapping = sa.Table(
        "bench_replica_map", meta,
        sa.Column("old", sa.String(32)), sa.Column("new", sa.String(32), primary_key=True),
        sa.Column("rep", sa.String(32)), sa.Column("name", sa.String(250)),
        prefixes=["TEMPORARY"],
    )  # fmt: skip
    pairs: list[tuple[str, str]] = []
    try:
        with engine.begin() as conn:
            sources = conn.execute(
                sa.select(SqlRun.run_uuid, SqlRun.name, SqlTag.value)
                .join(SqlTag, SqlTag.run_uuid == SqlRun.run_uuid)
                .where(SqlRun.experiment_id == int(experiment_id),
                       SqlTag.key == "slamperf.replicate")
            ).all()  # fmt: skip
            have = 1 + max(int(rep) for _, _, rep in sources)
            rows = []
            for k in range(1, copies + 1):
                for run, name, rep in sources:
                    new_rep = str(int(rep) + k * have)
                    new = uuid.uuid4().hex
                    rows.append({"old": run, "new": new, "rep": new_rep,
                                 "name": f"{name.rsplit('-', 1)[0]}-{new_rep}"})  # fmt: skip
                    pairs.append((run, new))
            mapping.create(conn)
            conn.execute(mapping.insert(), rows)
            joined = mapping.c.old == SqlRun.run_uuid
            runs = SqlRun.__table__
            columns = [c.name for c in runs.columns]
            picked = [mapping.c.new if c == "run_uuid" else mapping.c.name if c == "name"
                      else runs.c[c] for c in columns]  # fmt: skip
            conn.execute(
                runs.insert().from_select(columns, sa.select(*picked).join(mapping, joined))
            )
            for model in (SqlTag, SqlParam, SqlMetric, SqlLatestMetric):
                table = model.__table__
                columns = [c.name for c in table.columns]
                value = table.c.value
                if model is SqlTag:
                    value = sa.case((table.c.key == RUN_NAME_TAG, mapping.c.name),
                                    (table.c.key == "slamperf.replicate", mapping.c.rep),
                                    else_=table.c.value)  # fmt: skip
                picked = [mapping.c.new if c == "run_uuid" else value if c == "value"
                          else table.c[c] for c in columns]  # fmt: skip
                query = sa.select(*picked).join(mapping, mapping.c.old == table.c.run_uuid)
                conn.execute(table.insert().from_select(columns, query))
            mapping.drop(conn)
    finally:
        engine.dispose()
    return pairs


def _check_replicas(uri: str, experiment_id: str, pairs: list[tuple[str, str]]) -> int:
    """The copies read through ``MlflowClient`` as their MLflow-written sources do.

    A few copies (one of a run with every epoch among them): ``get_run`` gives the same
    info (status, times, lifecycle, experiment, artifact URI), params, latest metrics and
    tags but for the replicate and the name, ``get_metric_history`` the same points; and
    ``search_runs`` by the replicate tag finds each copy's replicate as 18 runs. Raises
    ``SystemExit`` on the first difference. Returns how many copies were compared.
    """
    from mlflow import MlflowClient

    from slamperf.tracking.runs import RUN_NAME_TAG

    client = MlflowClient(tracking_uri=uri)
    picks = [pairs[i] for i in sorted({0, len(pairs) // 3, len(pairs) - 1})]
    first = client.search_runs([experiment_id], "tags.`slamperf.replicate` = '0'")
    full = {r.info.run_id for r in first}  # the runs with every epoch
    copies = [p for p in pairs if p[0] in full]
    picks.append(copies[len(copies) // 2])

    def same(what: str, a, b) -> None:
        if a != b:
            raise SystemExit(f"replicated run differs from its source in {what}: {a} != {b}")

    for old, new in picks:
        a, b = client.get_run(old), client.get_run(new)
        for field in ("status", "start_time", "end_time", "lifecycle_stage", "experiment_id",
                      "artifact_uri", "user_id"):  # fmt: skip
            same(field, getattr(a.info, field), getattr(b.info, field))
        same("params", a.data.params, b.data.params)
        same("metrics", a.data.metrics, b.data.metrics)
        rep = b.data.tags["slamperf.replicate"]
        same("name", b.info.run_name, f"{a.info.run_name.rsplit('-', 1)[0]}-{rep}")
        same("name tag", b.data.tags[RUN_NAME_TAG], b.info.run_name)
        skip = {RUN_NAME_TAG, "slamperf.replicate"}
        same("tags", {k: v for k, v in a.data.tags.items() if k not in skip},
             {k: v for k, v in b.data.tags.items() if k not in skip})  # fmt: skip
        key = "val.t.kappa"
        history = [(m.step, m.value, m.timestamp) for m in client.get_metric_history(old, key)]
        same(f"history of {key}", history,
             [(m.step, m.value, m.timestamp) for m in client.get_metric_history(new, key)])  # fmt: skip
        found = client.search_runs([experiment_id], f"tags.`slamperf.replicate` = '{rep}'")
        same(f"runs of replicate {rep}", len(found), 18)
    return len(picks)


def _served_read(uri: str, experiment: str, tmp: Path) -> dict[str, float]:
    """The results table and the figures through an ``http://`` MLflow server on ``uri``
    (``slamperf mlflow serve``'s server, 2 workers, on this machine): ``search_runs`` over
    REST, as every store that is not a database is read, in start-time slices asked at once
    (``select._served_search``), and as before in one search (``*_before_s``), in the same
    process on the same server. Timed on a warm server: a worker's first request opens its
    store (10-50 s on this VM under load, seen in the server's log), which a long-lived
    server pays once."""
    from mlflow import MlflowClient

    from slamperf.tracking.figures import build_figures
    from slamperf.tracking.serve import ServerSpec, running
    from slamperf.tracking.store import experiment_id
    from slamperf.tracking.tables import results_table, write_results_table

    out: dict[str, float] = {}
    spec = ServerSpec(backend_uri=uri, artifacts=tmp / "served", port=0)
    with running(spec, timeout=300, log=tmp / "server.log") as url:
        client = MlflowClient(tracking_uri=url)
        exp_id = experiment_id(url, experiment)
        start = time.perf_counter()
        for _ in range(6):  # each worker's first request, most likely all of them
            client.search_runs([exp_id], max_results=1)
        out["http_warm_up_s"] = round(time.perf_counter() - start, 3)
        for when, patch in [("_before", _one_served_search), ("", contextlib.nullcontext)]:
            with patch():
                start = time.perf_counter()
                table = results_table(client, exp_id)
                write_results_table(table, tmp / f"results-http{when}")
                out[f"http_results_table{when}_s"] = round(time.perf_counter() - start, 3)
                out[f"http_table_rows{when}"] = len(table)
                start = time.perf_counter()
                where = {"slamperf.replicate": "0", "slamperf.split": "random"}
                build_figures(url, experiment, tmp / f"figures-http{when}", where=where)
                out[f"http_figures{when}_s"] = round(time.perf_counter() - start, 3)
    return out


@contextlib.contextmanager
def _one_served_search() -> Iterator[None]:
    """An ``http://`` server's runs in one search, page after page, as before 20 Dec."""
    from slamperf.tracking import select

    saved = select._served_search
    select._served_search = select._all_pages
    try:
        yield
    finally:
        select._served_search = saved


def _grow_store(client, exp_id: str, reps: range, tmp: Path) -> float:
    """Seconds to log 18 runs for each replicate in ``reps`` (as :func:`_fill_store`)."""
    rng = np.random.default_rng(reps.start)
    start = time.perf_counter()
    for rep in reps:
        epochs = range(EPOCHS) if rep == 0 else [EPOCHS - 1]
        for point in _paper_points():
            _log_run(client, exp_id, point, rep, epochs, rng, tmp)
    return time.perf_counter() - start


def bench_large(
    tmp: Path, replicates: tuple[int, ...], backends: tuple[str, ...], logged: int, http_upto: int
) -> dict:
    """One store per backend grown through the sizes 18 x ``replicates`` (108 / 1,008 /
    10,080 by default): logged through ``MlflowClient`` up to ``logged`` replicates (write
    time cumulative, the same rows as a fresh store of that size), then by
    :func:`_replicate_runs` (checked by :func:`_check_replicas`); at each size the results
    table and the figures as now, as before (``search_runs``) at logged sizes, and through
    an ``http://`` server up to ``http_upto`` replicates."""
    from mlflow import MlflowClient

    from slamperf.tracking.store import init_store

    result: dict[str, Any] = {}
    for backend in backends:
        folder = tmp / f"large-{backend}"
        folder.mkdir()
        runs = []
        with contextlib.ExitStack() as stack:
            uri = _store_uri(stack, backend, folder)
            if uri is None:
                continue
            info = init_store(uri, "scale", folder / "artifacts")
            client = MlflowClient(tracking_uri=info.tracking_uri)
            have, written = 0, 0.0
            for reps in replicates:
                out: dict[str, Any] = {"runs": 18 * reps}
                size = folder / str(reps)
                size.mkdir()
                if reps <= logged:
                    written += _grow_store(client, info.experiment_id, range(have, reps), size)
                    out["write_s"] = round(written, 2)
                    out["write_per_run_ms"] = round(1000 * written / (18 * reps), 1)
                else:
                    if reps % have:
                        raise SystemExit(f"--large-replicates: {reps} is not a multiple of {have}")
                    start = time.perf_counter()
                    pairs = _replicate_runs(uri, info.experiment_id, reps // have - 1)
                    out["replicate_s"] = round(time.perf_counter() - start, 2)
                    out["replicas_checked"] = _check_replicas(uri, info.experiment_id, pairs)
                have = reps
                read = _read_side(uri, "scale", size, before=reps <= logged)
                out.update(read)
                if reps <= http_upto:
                    out.update(_served_read(uri, "scale", size))
                out["load"] = round(os.getloadavg()[0], 2)
                runs.append(out)
                print(f"large {backend} {out}", flush=True)
        n = [r["runs"] for r in runs]
        keys = sorted(
            {
                k
                for r in runs
                for k in r
                if k.endswith("_s") and k not in ("replicate_s", "http_warm_up_s")
            }
        )
        fits = {}
        for key in keys:
            have_key = [r for r in runs if key in r]
            if len(have_key) > 1:
                fits[f"exponent_{key}"] = exponent([r["runs"] for r in have_key],
                                                   [r[key] for r in have_key])  # fmt: skip
        result[backend] = {"runs": runs, "sizes": n, **fits}
    return result


# ---------------------------------------------------------------- merge


def _task_stores(tmp: Path, count: int) -> tuple[list[str], Path, dict[str, float]]:
    """``count`` per-task SQLite stores as an array of a grid leaves them, and the target.

    The target: a store with the launch's parent run (``slamperf mlflow launch`` made it
    there). Each task: its own store file and artifact folder, one FINISHED run of a grid
    point (points of the paper grid, then replicates) with all 30 epochs of the project's
    metrics, its params and tags, the parent link to the launch and the final matrices.
    Each store is a copy of one migrated empty store (as the tests do), so the build does
    not run MLflow's migrations ``count`` times.
    """
    import shutil

    from mlflow import MlflowClient

    from slamperf.tracking.runs import PARENT_TAG, start_launch_run
    from slamperf.tracking.store import init_store, migrate, sqlite_uri

    template = tmp / "template.db"
    migrate(sqlite_uri(template))
    target = tmp / "target.db"
    shutil.copyfile(template, target)
    info = init_store(sqlite_uri(target), "scale", tmp / "target-artifacts")
    parent = start_launch_run(info.tracking_uri, info.experiment_id, {"grid": "scale"}).run_id
    rng = np.random.default_rng(2)
    points = _paper_points()
    sources = []
    start = time.perf_counter()
    for i in range(count):
        folder = tmp / "tasks" / f"{i:04d}"
        folder.mkdir(parents=True)
        shutil.copyfile(template, folder / "mlflow.db")
        task = init_store(sqlite_uri(folder / "mlflow.db"), "scale")
        client = MlflowClient(tracking_uri=task.tracking_uri)
        _log_run(client, task.experiment_id, points[i % len(points)], i // len(points),
                 range(EPOCHS), rng, folder, {PARENT_TAG: parent})  # fmt: skip
        sources.append(str(folder / "mlflow.db"))
    build = time.perf_counter() - start
    return sources, target, {"build_s": round(build, 2),
                             "build_per_store_ms": round(1000 * build / count, 1)}  # fmt: skip


@contextlib.contextmanager
def _metric_by_metric() -> Iterator[None]:
    """The merge as before 19 Dec (late evening): each run's histories read by
    ``get_metric_history``, one query per metric (as on a source that is not a database)."""
    from slamperf.tracking import merge

    saved = merge.database_engine
    merge.database_engine = lambda _uri: None
    try:
        yield
    finally:
        merge.database_engine = saved


def bench_merge(tmp: Path, sizes: tuple[int, ...]) -> dict[str, Any]:
    """``slamperf mlflow merge`` of the first n per-task stores into a copy of the target."""
    import shutil

    from slamperf.tracking.merge import merge

    sources, target, build = _task_stores(tmp / "merge", max(sizes))
    print(f"merge: stores built {build}", flush=True)
    runs = []
    for n in sizes:
        out: dict[str, Any] = {"runs": n}
        for when, patch in (("_before", _metric_by_metric), ("", contextlib.nullcontext)):
            into = target.with_name(f"into-{n}{when}.db")
            shutil.copyfile(target, into)
            start = time.perf_counter()
            with patch():
                report = merge(sources[:n], str(into))
            spent = time.perf_counter() - start
            if report.copied != n:
                raise SystemExit(f"merge of {n} stores copied {report.copied} runs")
            out[f"merge{when}_s"] = round(spent, 2)
            out[f"merge{when}_per_run_ms"] = round(1000 * spent / n, 1)
            into.unlink()  # the VM's disk is small: 300 runs' copies are ~0.5 GB
        runs.append(out)
        print(f"merge {out}", flush=True)
    n = [r["runs"] for r in runs]
    keys = [k for k in runs[0] if k.endswith("_s")]
    return {"stores": build, "runs": runs,
            **{f"exponent_{k}": exponent(n, [r[k] for r in runs]) for k in keys}}  # fmt: skip


def _timed_merge(what: str, sources: list[str], into: str, n: int, extra: int = 0) -> dict:
    """Seconds of one merge of ``n`` task runs (+ ``extra`` other runs) into ``into``."""
    from slamperf.tracking.merge import merge

    spent: dict[str, float] = {}
    with timed(spent):
        report = merge(sources, into)
    if report.copied != n + extra:
        raise SystemExit(f"merge {what} of {n} runs copied {report.copied}")
    return {f"merge_{what}_s": round(spent["wall_s"], 2),
            f"merge_{what}_per_run_ms": round(1000 * spent["wall_s"] / n, 1),
            f"merge_{what}_cpu_s": round(spent["cpu_s"], 2),
            f"merge_{what}_cpu_per_run_ms": round(1000 * spent["cpu_s"] / n, 1)}  # fmt: skip


def _server_cpu() -> float:
    """CPU seconds so far of the server this process started (``serve.running``: its own
    session) and every process of that session (its workers), from /proc: the workers are
    killed with the server, so their time never reaches this process's children's."""
    tick = os.sysconf("SC_CLK_TCK")
    stats = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        with contextlib.suppress(OSError):
            # after "pid (comm)": state ppid pgrp session ... utime stime (fields 14, 15)
            stats.append(stat.read_text().rsplit(")", 1)[1].split())
    sessions = {int(f[3]) for f in stats if int(f[1]) == os.getpid() and int(f[3]) != os.getsid(0)}
    return sum(int(f[11]) + int(f[12]) for f in stats if int(f[3]) in sessions) / tick


def bench_merge_ways(
    tmp: Path, sizes: tuple[int, ...], http_upto: int, postgres: bool = True
) -> dict[str, Any]:
    """``slamperf mlflow merge`` of n per-task SQLite stores (as ``merge``) into a copy of the
    SQLite target, into PostgreSQL (a fresh schema a size, the launch's run copied there
    first), and from an ``http://`` server serving the SQLite target the first merge made
    (its n runs) into another copy of the target (up to ``http_upto`` runs).

    In PostgreSQL the tasks' parent link names the SQLite target's launch run, which is not
    there: each copy keeps it (the merge warns) after one ``get_run`` looking for it.
    ``postgres`` False (section ``merge_http``): SQLite and ``http://`` only.
    """
    import logging
    import shutil

    from slamperf.tracking.merge import merge
    from slamperf.tracking.serve import ServerSpec, running
    from slamperf.tracking.store import sqlite_uri

    logging.getLogger("slamperf.tracking.merge").setLevel(logging.ERROR)  # the kept links
    sources, target, build = _task_stores(tmp / "merge", max(sizes))
    print(f"merge: stores built {build}", flush=True)
    runs = []
    for n in sizes:
        out: dict[str, Any] = {"runs": n}
        into = target.with_name(f"into-{n}.db")
        shutil.copyfile(target, into)
        out.update(_timed_merge("sqlite", sources[:n], str(into), n))
        with postgres_schema() as uri:
            if uri is not None and postgres:
                merge([str(target)], uri)  # the launch's run
                out.update(_timed_merge("postgres", sources[:n], uri, n))
        if n <= http_upto:
            again = target.with_name(f"again-{n}.db")
            shutil.copyfile(target, again)
            spec = ServerSpec(backend_uri=sqlite_uri(into), artifacts=tmp / f"served-{n}", port=0)
            with running(spec, timeout=300, log=tmp / f"server-{n}.log") as url:
                server = _server_cpu()
                # the served store also holds the launch's run, which the copy keeps
                out.update(_timed_merge("http", [url], str(again), n, extra=1))
                out["merge_http_server_cpu_s"] = round(_server_cpu() - server, 2)
            again.unlink()
        into.unlink()  # the VM's disk is small
        out["load"] = round(os.getloadavg()[0], 2)
        runs.append(out)
        print(f"merge ways {out}", flush=True)
    fits = {}
    for key in sorted({k for r in runs for k in r if k.endswith("_s")}):
        have = [r for r in runs if key in r]
        if len(have) > 1:
            fits[f"exponent_{key}"] = exponent([r["runs"] for r in have], [r[key] for r in have])
    return {"stores": build, "runs": runs, **fits}


# ---------------------------------------------------------------- labels


def bench_labels() -> dict[str, Any]:
    from bench_labels import ground_truth, label_all, noisy

    source, gts = ground_truth()
    runs = []
    for share in (0.25, 0.5, 1.0):
        cut = [g[: max(3, int(len(g) * share))] for g in gts]
        ests = [noisy(g, 100 + i) for i, g in enumerate(cut)]
        best = float("inf")
        for _ in range(3):
            start = time.perf_counter()
            label_all(cut, ests)
            best = min(best, time.perf_counter() - start)
        frames = sum(len(g) for g in cut)
        runs.append({"frames": frames, "label_s": round(best, 4),
                     "per_frame_us": round(1e6 * best / frames, 2)})  # fmt: skip
    return {"data": source, "runs": runs,
            "exponent": exponent([r["frames"] for r in runs], [r["label_s"] for r in runs])}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--only", default="plan,grid,mlflow,table,labels")
    parser.add_argument("--grid-sizes", default="18,1000,5000")
    parser.add_argument("--submit-sizes", help="grid sizes to submit (default: all)")
    parser.add_argument("--max-array-size", type=int, help="instead of the cluster's")
    parser.add_argument("--replicates", default="2,17,56", help="x 18 runs per store")
    parser.add_argument("--stores", default="sqlite,postgres")
    parser.add_argument("--large-replicates", default="6,56,560",
                        help="x 18 runs: the large section's store sizes")  # fmt: skip
    parser.add_argument("--large-logged", type=int, default=56,
                        help="replicates logged through MLflow; the rest copied by SQL")  # fmt: skip
    parser.add_argument("--http-upto", type=int, default=56,
                        help="replicates up to which the large section reads over http://")  # fmt: skip
    parser.add_argument("--merge-sizes", default="18,100,300", help="per-task stores merged")
    parser.add_argument("--http-merge-upto", type=int, default=100,
                        help="merge_ways: sizes up to which a merge from http:// runs")  # fmt: skip
    parser.add_argument("--merge", type=Path, help="add to this earlier scale.json's figures")
    args = parser.parse_args()
    only = args.only.split(",")
    figures: dict[str, Any] = {}
    if args.merge and args.merge.is_file():
        figures = json.loads(args.merge.read_text())["figures"]
    figures["load_at_start"] = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="bench-scale-") as tmp_name:
        tmp = Path(tmp_name)
        if "table" in only:
            figures["table"] = bench_table()
        if "labels" in only:
            figures["labels"] = bench_labels()
            print(f"labels: {figures['labels']}", flush=True)
        if "grid" in only:
            sizes = tuple(int(s) for s in args.grid_sizes.split(","))
            submit_sizes = (
                tuple(int(s) for s in args.submit_sizes.split(",")) if args.submit_sizes else None
            )
            figures["grid"] = bench_grid(tmp, sizes, submit_sizes, args.max_array_size)
            figures["grid"]["max_array_size"] = args.max_array_size or "the cluster's"
        if "rows" in only:
            sizes = tuple(int(s) for s in args.grid_sizes.split(","))
            figures["rows"] = bench_rows(tmp, sizes)
        if "plan" in only:
            figures["plan"] = bench_plan(tmp)
            print(f"plan: {figures['plan']}", flush=True)
        if "mlflow" in only:
            reps = tuple(int(s) for s in args.replicates.split(","))
            figures["mlflow"] = bench_mlflow(tmp, reps, tuple(args.stores.split(",")))
        if "large" in only:
            reps = tuple(int(s) for s in args.large_replicates.split(","))
            figures["large"] = bench_large(tmp, reps, tuple(args.stores.split(",")),
                                           args.large_logged, args.http_upto)  # fmt: skip
        if "merge" in only:
            sizes = tuple(int(s) for s in args.merge_sizes.split(","))
            figures["merge"] = bench_merge(tmp, sizes)
        if "merge_ways" in only:
            sizes = tuple(int(s) for s in args.merge_sizes.split(","))
            figures["merge_ways"] = bench_merge_ways(tmp, sizes, args.http_merge_upto)
        if "merge_http" in only:
            sizes = tuple(int(s) for s in args.merge_sizes.split(","))
            figures["merge_http"] = bench_merge_ways(tmp, sizes, max(sizes), postgres=False)
    figures["load_at_end"] = os.getloadavg()[0]
    for section in only:  # a --merge keeps each section's own date and load
        if isinstance(figures.get(section), dict):
            figures[section]["measured"] = {
                "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                "load_at_start": round(figures["load_at_start"], 2),
                "load_at_end": round(figures["load_at_end"], 2),
            }
    figures["target_exponent"] = TARGET_EXPONENT
    write_result("scale", figures)


if __name__ == "__main__":
    main()
