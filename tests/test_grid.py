"""Grid expansion, manifest round trip, array specs and sacct parsing (no SLURM needed)."""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest
import yaml

from slamperf.config import config_hash, load_study
from slamperf.errors import ConfigError, DatasetError, WorkflowError
from slamperf.grid import submit
from slamperf.grid.expand import (
    GridSpec,
    expand_grid,
    identity,
    load_spec,
    set_dotted,
)
from slamperf.grid.manifest import read_manifest, read_manifest_row, write_manifest
from slamperf.grid.slurm import (
    ArrayChunk,
    TaskState,
    TaskStatus,
    array_spec,
    parse_sacct,
    split_array,
)
from slamperf.grid.submit import array_task_row

# Only the study and labels sections: their schemas are the stable ones this test relies on.
BASE = {"study": {"name": "gridtest", "seed": 3}, "labels": {"delta": 1, "leakage_k": [1, 5]}}
GRID = {
    "product": {"study.seed": [0, 1]},
    "hypotheses": [
        {
            "name": "classification",
            "product": {
                "labels.split.kind": ["random", "sequence", "loso", "block"],
                "labels.classes": [3, 5],
            },
            "tags": {"experiment_group": "exp2"},
        },
        {"name": "regression", "set": {"labels.delta": 2}},
    ],
}


def _write(path: Path, data: dict) -> Path:
    path.write_text(yaml.safe_dump(data))
    return path


def _points(grid: dict = GRID, base: dict = BASE):
    return expand_grid(GridSpec.from_dict(grid), load_study(base))


def test_expand_counts_order_and_overrides() -> None:
    points = _points()
    # (4 splits x 2 class counts + 1 regression) x 2 seeds
    assert len(points) == 18
    assert [p.index for p in points] == list(range(18))
    expected = [
        {"study.seed": s, "labels.split.kind": f, "labels.classes": k}
        for s, f, k in itertools.product([0, 1], ["random", "sequence", "loso", "block"], [3, 5])
    ]
    assert [dict(p.overrides) for p in points[:16]] == expected
    assert [p.hypothesis for p in points] == ["classification"] * 16 + ["regression"] * 2
    reg = points[16]
    assert reg.config["labels"]["delta"] == 2
    assert reg.config["study"]["seed"] == 0
    assert points[3].config["labels"]["split"]["kind"] == "sequence"
    assert points[3].config["labels"]["classes"] == 5
    # untouched base values survive, schema defaults filled in
    assert points[3].config["labels"]["leakage_k"] == [1, 5]
    assert points[3].config["labels"]["split"]["val_fraction"] == pytest.approx(0.2)
    assert points[0].tags == {"experiment_group": "exp2"} and points[16].tags == {}


def test_ids_are_config_hashes_stable_and_ignore_run_sections() -> None:
    points = _points()
    for p in points:
        # labels.aggregate at its default ("first") is hashed as before the key existed
        assert p.config["labels"]["aggregate"] == "first"
        labels = {k: v for k, v in p.config["labels"].items() if k != "aggregate"}
        assert p.id == config_hash({**p.config, "labels": labels})
        assert len(p.id) == 16
    assert len({p.id for p in points}) == len(points)
    again = _points()
    assert [p.id for p in again] == [p.id for p in points]
    # adding a point or changing only resources-like sections keeps every other id
    bigger = json.loads(json.dumps(GRID))
    bigger["product"]["study.seed"].append(2)
    ids = {p.id for p in _points(bigger)}
    assert {p.id for p in points} <= ids and len(ids) == 27
    base_with_grid = {**BASE, "grid": {"max_parallel": 7}}
    assert [p.id for p in _points(base=base_with_grid)] == [p.id for p in points]
    assert "grid" not in identity(base_with_grid)
    # a different base value changes the ids
    other = {**BASE, "labels": {**BASE["labels"], "leakage_k": [1]}}
    assert not ({p.id for p in _points(base=other)} & {p.id for p in points})


def test_points_share_no_mutable_part_with_each_other_or_the_base() -> None:
    base = load_study(BASE)
    points = expand_grid(GridSpec.from_dict(GRID), base)
    fresh = [dict(p.config) for p in _points()]
    for section in points[0].config.values():  # every section of one point emptied
        if isinstance(section, dict):
            section.clear()
    points[1].config["labels"]["leakage_k"].append(99)
    assert base == load_study(BASE)
    assert [p.config for p in points[2:]] == fresh[2:]


def test_duplicate_configurations_refused() -> None:
    grid = {"product": {"labels.classes": [3, 4]},
            "hypotheses": [{"name": "a"}, {"name": "b", "set": {"labels.classes": 3}}]}  # fmt: skip
    with pytest.raises(WorkflowError, match=r"duplicate configuration: point 2 \(b .*point 0 \(a"):
        _points(grid)
    # a value equal to the base's default is a duplicate as well
    with pytest.raises(WorkflowError, match="duplicate configuration"):
        _points({"product": {"labels.delta": [1, 1]}})
    with pytest.raises(WorkflowError, match="duplicate name"):
        GridSpec.from_dict({"hypotheses": [{"name": "x"}, {"name": "x"}]})


def test_bad_key_and_value_named(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"point 0 \(default\).*labels.split.kind"):
        _points({"product": {"labels.split.kind": ["hinge"]}})
    with pytest.raises(ConfigError, match=r"labels.split.sead: unknown key; did you mean 'seed'"):
        _points({"product": {"labels.split.sead": [1]}})
    with pytest.raises(WorkflowError, match=r"'labels.delta' is a int, not a mapping"):
        set_dotted({"labels": {"delta": 1}}, "labels.delta.x", 1)
    bad = _write(tmp_path / "g.yaml", {"product": {"study.seed": []}, "hypothesis": []})
    with pytest.raises(ConfigError) as err:
        load_spec(bad)
    assert f"{bad}: hypothesis: unknown key; did you mean 'hypotheses'?" in str(err.value)
    assert f"{bad}: product.study.seed:" in str(err.value)


def test_manifest_round_trip_csv_and_parquet(tmp_path: Path) -> None:
    points = _points()
    for name in ("manifest.csv", "manifest.parquet"):
        out = tmp_path / name
        write_manifest(points, out, tmp_path / "runs")
        manifest = read_manifest(out)
        assert [r.id for r in manifest.rows] == [p.id for p in points]
        for row, point in zip(manifest.rows, points, strict=True):
            assert row.overrides == dict(point.overrides)
            assert row.tags == dict(point.tags)
            assert row.load_config() == point.config
            assert row.run_dir == (tmp_path / "runs" / point.id).resolve()
        assert manifest.row(5).index == 5 and manifest.by_id(points[7].id).index == 7
        with pytest.raises(WorkflowError, match="no row with index 18"):
            manifest.row(18)
        # what one array task reads: the same row as the whole manifest gives
        assert [read_manifest_row(out, i) for i in range(18)] == list(manifest.rows)
        with pytest.raises(WorkflowError, match="no row with index 18"):
            read_manifest_row(out, 18)
    assert sorted(p.name for p in (tmp_path / "configs").iterdir()) == sorted(
        f"{p.id}.yaml" for p in points
    )
    frame = pd.read_csv(tmp_path / "manifest.csv")
    assert list(frame.columns[:5]) == ["index", "id", "hypothesis", "config", "run_dir"]


def test_manifest_configs_are_the_text_pyyaml_writes(tmp_path: Path) -> None:
    """Each config file is what ``yaml.safe_dump`` (PyYAML's Python emitter) writes of the
    point's config, though shared sections are written once and libyaml emits them."""
    from slamperf.grid.expand import GridPoint

    shared = {"z_last": [1, 2.0, "3", True, None], "a": {"é": "ünï", "lr": 1e-3, "neg": -0.0}}
    configs = [
        {"study": {"name": "t", "seed": 1}, "train": shared},
        {"study": {"name": "t", "seed": 1.0}, "train": shared},  # 1 and 1.0 differ
        {"study": {"name": "t", "seed": "1"}, "train": {**shared, "k": {1: "v"}}},
        {"study": {"name": "t", "seed": True}, "train": {**shared, "k": {"1": "v"}}},
        {"train": shared, "study": {"name": "t"}},  # section order kept
        {},
    ]
    points = [GridPoint(i, f"{i:04x}", "h", {}, c) for i, c in enumerate(configs)]
    manifest = write_manifest(points, tmp_path / "manifest.csv", tmp_path / "runs")
    for row, config in zip(read_manifest(manifest).rows, configs, strict=True):
        assert row.config_path.read_text() == yaml.safe_dump(config, sort_keys=False)
        assert row.load_config() == config


def test_a_task_reads_its_row_through_the_offsets_and_falls_back_when_they_do_not_fit(
    tmp_path: Path, monkeypatch
) -> None:
    """One array task's row from the header and its own record (quotes, commas and newlines
    in cells included); a manifest rewritten by other means is read whole, as before."""
    from slamperf.grid import manifest as manifest_module
    from slamperf.grid.expand import GridPoint

    tags = [{"note": 'a, "quoted"\nline'}, {"note": "plain"}, {}, {"note": "é\r\nx"}]
    points = [
        GridPoint(i, f"{i:04x}", "h", {"train.lr": 0.1 * i}, {"study": {"seed": i}}, t)
        for i, t in enumerate(tags)
    ]
    out = write_manifest(points, tmp_path / "manifest.csv", tmp_path / "runs")
    whole = read_manifest(out).rows
    assert whole[0].tags == {"note": 'a, "quoted"\nline'}
    with monkeypatch.context() as m:  # the whole file is never parsed
        m.setattr(manifest_module, "_frame", lambda _path: pytest.fail("parsed whole"))
        assert [read_manifest_row(out, i) for i in range(4)] == list(whole)
    with pytest.raises(WorkflowError, match="no row with index 4"):
        read_manifest_row(out, 4)
    # rewritten by hand (pandas): rows reordered and renumbered, the offsets now stale
    frame = pd.read_csv(out, dtype=str, keep_default_na=False).iloc[[1, 0, 2, 3]]
    frame["index"] = ["0", "1", "2", "3"]
    frame.to_csv(out, index=False)
    assert read_manifest_row(out, 0).id == points[1].id
    assert read_manifest_row(out, 1).tags == {"note": 'a, "quoted"\nline'}
    (tmp_path / ".manifest.csv.rows").unlink()
    assert read_manifest_row(out, 3).id == points[3].id


def test_manifest_paths_relative_and_missing(tmp_path: Path) -> None:
    points = _points()[:3]
    write_manifest(points, tmp_path / "a" / "manifest.csv", tmp_path / "a" / "runs")
    moved = tmp_path / "b"
    (tmp_path / "a").rename(moved)
    manifest = read_manifest(moved / "manifest.csv")
    assert manifest.rows[0].config_path.is_file()
    assert [r.index for r in manifest.missing()] == [0, 1, 2]
    done = manifest.rows[1].result_path
    done.parent.mkdir(parents=True)
    done.write_text("{}")
    assert [r.index for r in manifest.missing()] == [0, 2]


def test_manifest_malformed(tmp_path: Path) -> None:
    bad = tmp_path / "m.csv"
    bad.write_text("index,id,hypothesis,config\n0,a,b,c\n")
    with pytest.raises(WorkflowError, match=r"missing column\(s\) \['run_dir'\]"):
        read_manifest(bad)
    bad.write_text("index,id,hypothesis,config,run_dir\n0,a,b,c,d\n2,a,b,c,d\n")
    with pytest.raises(WorkflowError, match=r"m.csv:3: index 2, expected 1"):
        read_manifest(bad)
    with pytest.raises(WorkflowError, match=r"m.csv:3: index 2, expected 1"):
        read_manifest_row(bad, 0)
    with pytest.raises(WorkflowError, match=r"must end in .csv or .parquet"):
        read_manifest(tmp_path / "m.txt")


def test_array_spec() -> None:
    assert array_spec([0, 1, 2, 5, 7, 8], 4) == "0-2,5,7-8%4"
    assert array_spec([3]) == "3"
    assert array_spec([9, 2, 3, 2]) == "2-3,9"
    with pytest.raises(WorkflowError):
        array_spec([])


@pytest.mark.parametrize(
    ("rows", "limit", "arrays"),
    [(range(50), 11, 5), (range(5000), 1001, 5), (range(1001), 1001, 1), (range(1002), 1001, 2)],
)
def test_split_array_keeps_task_ids_below_max_array_size(rows, limit, arrays) -> None:
    chunks = split_array(rows, limit)
    assert len(chunks) == arrays == -(-len(rows) // limit)  # ceil: consecutive rows pack fully
    assert all(0 <= t < limit for c in chunks for t in c.task_ids)
    back = [c.offset + t for c in chunks for t in c.task_ids]
    assert back == list(rows)  # every row once, in order


def test_split_array_of_a_rerun_and_refusals() -> None:
    # a rerun's scattered rows: by hand, limit 11 -> [3, 4, 13] from 3, [15] from 15, ...
    chunks = split_array([4000, 15, 3, 4, 13, 3], 11)
    assert [(c.offset, c.task_ids) for c in chunks] == [(3, [0, 1, 10]), (15, [0]), (4000, [0])]
    # rows that fit keep their index as task id (as before arrays were split)
    assert [(c.offset, c.task_ids) for c in split_array([7, 2], 11)] == [(0, [2, 7])]
    with pytest.raises(WorkflowError, match="MaxArraySize is 0"):
        split_array([0], 0)


def test_array_task_row_adds_the_chunk_offset() -> None:
    assert array_task_row({"SLURM_ARRAY_TASK_ID": "7", "SLAMPERF_INDEX_OFFSET": "22"}) == 29
    assert array_task_row({"SLURM_ARRAY_TASK_ID": "7"}) == 7
    with pytest.raises(WorkflowError, match="SLURM_ARRAY_TASK_ID is not set"):
        array_task_row({})
    with pytest.raises(WorkflowError, match="expected integers"):
        array_task_row({"SLURM_ARRAY_TASK_ID": "7", "SLAMPERF_INDEX_OFFSET": "x"})


def test_cli_submit_of_a_finished_grid_needs_no_template(tmp_path: Path) -> None:
    """grid.executor: jobs closes its launch with ``grid submit`` from the study's folder,
    where no ``slurm/array.sbatch`` lies: nothing to submit must not need a template."""
    spec = GridSpec.from_dict({"product": {"study.seed": [0, 1]}})
    manifest = write_manifest(
        expand_grid(spec, BASE), tmp_path / "g" / "manifest.csv", tmp_path / "runs"
    )
    for row in read_manifest(manifest).rows:
        row.run_dir.mkdir(parents=True)
        row.result_path.write_text("{}")
    summary = tmp_path / "done.json"
    cmd = [sys.executable, "-m", "slamperf", "grid", "submit", str(manifest), "--summary"]
    done = subprocess.run([*cmd, str(summary)], capture_output=True, text=True, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert json.loads(summary.read_text())["already_done"] == [0, 1]


def test_parse_sacct() -> None:
    text = "\n".join(
        [
            "77_0|78|COMPLETED|0:0",
            "77_1|79|FAILED|3:0",
            "77_2|80|CANCELLED by 0|0:15",
            "77_[3-5,8%2]|77|PENDING|0:0",
            "78|78|COMPLETED|0:0",
            "90_[0-2%1]|90|CANCELLED by 0|0:0",
            "90_0|91|CANCELLED by 0|0:0",
            "76_4|70|COMPLETED|0:0",
        ]
    )
    tasks = parse_sacct(text, "77")
    assert sorted(tasks) == [0, 1, 2, 3, 4, 5, 8]
    assert tasks[1].state is TaskState.FAILED and tasks[1].exit_code == "3:0"
    assert tasks[2].state is TaskState.CANCELLED and tasks[2].state.final
    assert tasks[4].state is TaskState.PENDING and not tasks[4].state.final
    assert tasks[0].raw_job_id == "78"
    cancelled = parse_sacct(text, "90")
    assert sorted(cancelled) == [0, 1, 2] and cancelled[0].raw_job_id == "91"
    assert {t.state for t in cancelled.values()} == {TaskState.CANCELLED}


def test_watch_waits_for_a_node_failed_task_that_slurm_requeued(monkeypatch) -> None:
    """A node lost under a ``--requeue`` task: accounting shows the old attempt's NODE_FAIL
    while the controller holds the task pending again; only its last attempt counts.

    Polls as slurmctld and slurmdbd answered them when slurmd was lost for longer than
    SlurmdTimeout (tests/test_faults.py), plus the moment between the attempt's end record and
    the new one that one ``sacct`` can land in. Task 1 lost its node and was not requeued.
    """
    polls = iter(
        [  # (sacct -X: task → state, squeue: tasks the controller holds)
            ({0: "RUNNING", 1: "RUNNING"}, {0, 1}),
            ({0: "NODE_FAIL", 1: "NODE_FAIL"}, {0}),
            ({0: "PENDING"}, {0}),
            ({0: "RUNNING"}, {0}),
            ({0: "COMPLETED"}, set()),
        ]
    )
    seen: list[set[int]] = []  # the queue as of the last sacct (the watcher asks it next)

    def states(jobs: list[str]) -> dict[str, dict[int, TaskStatus]]:
        sacct, queued = next(polls)
        seen.append(queued)
        return {"7": {i: TaskStatus(i, TaskState(s), "0:0", "7") for i, s in sacct.items()}}

    monkeypatch.setattr(submit.slurm, "arrays_states", states)
    monkeypatch.setattr(submit.slurm, "arrays_queued", lambda jobs: {"7": seen[-1]})
    done = submit._watch({"7": ArrayChunk(0, (0, 1))}, poll_seconds=0)
    assert {i: s.state for i, s in done.items()} == {
        0: TaskState.COMPLETED,
        1: TaskState.NODE_FAIL,
    }
    assert len(seen) == 5  # every poll asked: none skipped, none after the end


def test_cli_expand(tmp_path: Path) -> None:
    base = _write(tmp_path / "base.yaml", {**BASE, "grid": {"file": str(tmp_path / "g.yaml")}})
    _write(tmp_path / "g.yaml", GRID)
    out = tmp_path / "out" / "manifest.csv"
    cmd = [sys.executable, "-m", "slamperf", "grid", "expand", "--base", str(base), "--out"]
    done = subprocess.run([*cmd, str(out)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "18 configuration(s)" in done.stdout
    assert len(read_manifest(out).rows) == 18
    dup = _write(tmp_path / "dup.yaml", {"product": {"labels.delta": [1, 1]}})
    done = subprocess.run(
        [*cmd[:5], str(dup), *cmd[5:], str(tmp_path / "d.csv")], capture_output=True, text=True
    )
    assert done.returncode == 2
    assert "duplicate configuration" in done.stderr
    assert not (tmp_path / "d.csv").exists()


def test_task_observer_logs_label_plots_and_slam_run_json(tmp_path: Path, tmp_path_factory) -> None:
    """The grid-point training hands the observer what the label table was made from."""
    from mlflow import MlflowClient
    from test_tracking_support import migrated_template, store_copy, write_sidecar

    from slamperf.grid.manifest import ManifestRow
    from slamperf.tracking.store import init_store
    from slamperf.train.task import TrackingTarget, _observer, label_inputs

    backend = tmp_path / "labels" / "orbslam2"
    (backend / "plots").mkdir(parents=True)
    (backend / "plots" / "table_classes.png").write_bytes(b"\x89PNG\r\n\x1a\n")
    runs = {}
    for seq in ("01", "00"):
        run_dir = tmp_path / "slam" / seq
        run_dir.mkdir(parents=True)
        (run_dir / "run.json").write_text(json.dumps({"backend": "orbslam2", "sequence": seq}))
        runs[seq] = {"run_dir": str(run_dir)}
    split_table = backend / "split-abc" / "table.parquet"
    split_table.parent.mkdir()
    sidecar = write_sidecar(split_table.with_suffix(".json"))
    data = json.loads(sidecar.read_text())
    data.update(runs=runs, resplit_from={"table": str(backend / "table.parquet")})
    sidecar.write_text(json.dumps(data))
    assert label_inputs(sidecar) == (
        [backend / "plots" / "table_classes.png"],
        tmp_path / "slam" / "00" / "run.json",
    )
    # with repeats, the label noise beside the table goes with the label set
    (backend / "noise_plots").mkdir()
    (backend / "noise_plots" / "noise_noise.png").write_bytes(b"\x89PNG\r\n\x1a\n")
    pairwise = {
        f"rpe_{h}": {f: {"mean": m + (0.05 if h == "r" else 0.0)} for f, m in zip(
            ("qwk", "spearman", "agreement"), (0.8, 0.9, 0.6), strict=True)}
        for h in ("t", "r")
    }  # fmt: skip
    report = {"version": 1, "repeats": 3, "all": {"pairwise": pairwise}, "sequences": {}}
    (backend / "noise.json").write_text(json.dumps(report))
    noise = [backend / "noise_plots" / "noise_noise.png", backend / "noise.json"]
    assert label_inputs(sidecar)[0] == [backend / "plots" / "table_classes.png", *noise]

    info = init_store(store_copy(migrated_template(tmp_path_factory), tmp_path / "m.db"), "t")
    row = ManifestRow(0, "abcdef0123456789", "final", tmp_path / "c.yaml", tmp_path, {}, {})
    config = {"train": {"table": str(split_table), "loss": {"kind": "ce"}}}
    observer = _observer(row, config, TrackingTarget(info.tracking_uri, info.experiment_id))
    observer.on_start(config, tmp_path / "run")
    client = MlflowClient(info.tracking_uri)
    run = client.get_run(observer.run_id)
    assert run.data.tags["slamperf.slam_backend"] == "orbslam2"
    assert run.data.tags["slamperf.loss"] == "ce"
    # ... and its ceiling as metrics, for the evidence figures to read from MLflow
    noise_metrics = {k: v for k, v in run.data.metrics.items() if k.startswith("noise.")}
    assert noise_metrics == pytest.approx({
        "noise.t.qwk": 0.8, "noise.t.spearman": 0.9, "noise.t.agreement": 0.6,
        "noise.r.qwk": 0.85, "noise.r.spearman": 0.95, "noise.r.agreement": 0.65})  # fmt: skip
    logged = [a.path for a in client.list_artifacts(observer.run_id, "labels")]
    assert {"labels/table_classes.png", "labels/noise_noise.png", "labels/noise.json"} <= set(
        logged
    )
    # a sidecar without runs or plots gives nothing to log, not an error
    bare = write_sidecar(tmp_path / "bare.json")
    assert label_inputs(bare) == ([], None)
    bare.write_text("{not json")
    with pytest.raises(DatasetError, match=r"bare.json: unreadable label sidecar"):
        label_inputs(bare)
