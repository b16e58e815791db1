"""The Snakemake DAG: dry runs of the demo and the paper config, lint, refusals of bad input.

Dry runs go through the real ``snakemake`` on the real Snakefile; the KITTI root is a
fake one with the folder layout and empty files only, so a dry run that succeeds shows
that planning reads no image.
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
import yaml

from slamperf.config import read_yaml, study_config
from slamperf.errors import ConfigError, KittiFormatError, WorkflowError
from slamperf.grid.expand import grid_spec
from slamperf.workflow import args as wargs
from slamperf.workflow import plan as wf

REPO = Path(__file__).resolve().parents[1]
SNAKEMAKE = Path(sys.executable).with_name("snakemake")
PAPER_SEQS = [f"{i:02d}" for i in range(11)]


def _fake_kitti(root: Path, seqs: list[str] = PAPER_SEQS) -> Path:
    for seq in seqs:
        folder = root / "sequences" / seq
        for sub in ("image_0", "image_1", "velodyne"):
            (folder / sub).mkdir(parents=True)
        (folder / "calib.txt").touch()
        (folder / "times.txt").touch()
        (root / "poses").mkdir(exist_ok=True)
        (root / "poses" / f"{seq}.txt").touch()
    return root


def _snakemake(
    *args: str, repo: Path = REPO, workdir: Path | None = None
) -> subprocess.CompletedProcess[str]:
    """Snakemake on ``repo``'s Snakefile in a fresh, empty working directory.

    Never in the checkout: after ``make demo`` its results/ holds finished outputs, which
    would drop their jobs from the plan (and a run would write there). The working directory
    sees the configs and the SLURM profile through links, read-only as the rules use them.
    """
    if workdir is not None:  # the caller reads what the dry run wrote (resolved configs)
        workdir.mkdir(parents=True, exist_ok=True)
        return _snakemake_in(str(workdir), args, repo)
    with tempfile.TemporaryDirectory(prefix="slamperf-workflow-") as work:
        return _snakemake_in(work, args, repo)


def _snakemake_in(work: str, args: tuple[str, ...], repo: Path) -> subprocess.CompletedProcess[str]:
    for name in ("configs", "slurm"):
        if not (Path(work) / name).exists():
            (Path(work) / name).symlink_to(repo / name)
    cmd = [str(SNAKEMAKE), "--nolock", "--snakefile", str(repo / "Snakefile"),
           "--directory", work, *args]  # fmt: skip
    return subprocess.run(cmd, cwd=work, capture_output=True, text=True, timeout=300)


def _job_counts(output: str) -> dict[str, int]:
    table = output.split("Job stats:")[1].split("\n\n")[0]
    counts = {}
    for line in table.splitlines():
        m = re.match(r"^(\w+)\s+(\d+)$", line.strip())
        if m and m.group(1) != "total":
            counts[m.group(1)] = int(m.group(2))
    return counts


def test_paper_dry_run_lists_every_job(tmp_path: Path) -> None:
    root = _fake_kitti(tmp_path / "kitti")
    done = _snakemake("-n", "--configfile", "configs/kitti.yaml", "--config", f"kitti_root={root}")
    assert done.returncode == 0, done.stderr + done.stdout
    # 11 sequences x {orbslam2, loam}; one vocabulary for orbslam2 built from the sequences
    # (the config gives none); labels per backend; the grid trains on orbslam2's
    # labels re-split two ways (random 80/20, sequence-held-out); one array submission.
    # one preprocessing cache (orbslam2's labels at 128x416) serves both splits; every
    # point evaluated after the array job
    assert _job_counts(done.stdout) == {
        "vocabulary": 1, "slam_images": 1, "slam": 22, "label": 2, "split": 2, "grid_expand": 1,
        "cache": 1, "train_grid": 1, "evaluate": 18, "figures": 1, "summary": 1, "all": 1}  # fmt: skip
    assert f"--sequence {root}/sequences/10" in done.stdout or "sequences/10" in done.stdout


def test_paper_grid_plan() -> None:
    config = study_config({**read_yaml(REPO / "configs/kitti.yaml"), "kitti_root": "/x"})
    spec = grid_spec(config)
    from slamperf.grid.expand import expand_grid

    points = expand_grid(spec, config, tables_dir="results/labels/kitti-paper")
    assert len(points) == 18  # (4 freezing x {CE, EMD2} + MSE regression) x 2 splits
    losses = sorted({p.config["train"]["loss"]["kind"] for p in points})
    assert losses == ["ce", "emd2", "mse"]
    freezes = {p.config["train"]["freeze"]["schedule"] for p in points}
    assert freezes == {"new-only", "+fc-last", "+fc-all", "+conv5"}
    lrs = points[0].config["train"]["lrs"]
    assert (lrs["new"], lrs["classifier"], lrs["conv5"]) == (1e-3, 1e-4, 1e-5)
    kinds = sorted({p.config["labels"]["split"]["kind"] for p in points})
    assert kinds == ["random", "sequence"]
    tables = {p.config["train"]["table"] for p in points}
    assert len(tables) == 2 and all("/orbslam2/split-" in t for t in tables)
    assert sum(p.config["train"]["model"]["formulation"] == "regression" for p in points) == 2


def test_demo_dry_run_jobs_and_array_executor() -> None:
    _check_demo_plan(REPO)


def test_dry_runs_ignore_what_a_demo_left_in_the_checkout(tmp_path: Path) -> None:
    """The README's order, ``make demo`` then ``make test``: a checkout whose results/ holds
    the demo's outputs (here those of mlflow_init and slam_images, which went missing from the
    plan when the tests ran in the checkout) still gets the full plan."""
    checkout = tmp_path / "checkout"
    checkout.mkdir()
    for name in ("Snakefile", "workflow", "configs", "slurm"):
        (checkout / name).symlink_to(REPO / name)
    for done in ("results/mlflow/demo.experiment_id", "results/slam/demo/images.json"):
        (checkout / done).parent.mkdir(parents=True, exist_ok=True)
        (checkout / done).write_text("1\n")
    inside = subprocess.run([str(SNAKEMAKE), "--nolock", "-n"], cwd=checkout,
                            capture_output=True, text=True, timeout=300)  # fmt: skip
    assert inside.returncode == 0, inside.stderr + inside.stdout
    # the old way (cwd = checkout) loses both jobs: what this test guards against
    assert not {"mlflow_init", "slam_images"} & set(_job_counts(inside.stdout))
    _check_demo_plan(checkout)


def _check_demo_plan(repo: Path) -> None:
    done = _snakemake("-n", repo=repo)
    assert done.returncode == 0, done.stderr + done.stdout
    assert _job_counts(done.stdout) == {
        "synth": 1, "vocabulary": 1, "slam_images": 1, "slam": 6, "label": 2, "split": 1, "grid_expand": 1,
        "cache": 1, "mlflow_init": 1, "grid_launch": 1, "train": 2, "evaluate": 2, "train_grid": 1,
        "figures": 1, "summary": 1, "all": 1}  # fmt: skip
    array = _snakemake("-n", "--config", "grid={executor: array}", repo=repo)
    assert array.returncode == 0, array.stderr + array.stdout
    counts = _job_counts(array.stdout)
    assert counts["train_grid"] == 1 and "train" not in counts and "mlflow_init" not in counts
    assert "grid_launch" not in counts  # grid submit makes the parent run itself
    assert counts["evaluate"] == 2
    assert "slamperf grid submit" in _snakemake("-n", "-p", "--config", "grid={executor: array}",
                                                "--forcerun", "train_grid", repo=repo).stdout  # fmt: skip


def test_the_monitor_runs_only_when_enabled(tmp_path: Path) -> None:
    """Off in the demo (its plan above has no monitor job); on, one per grid point on the
    split's held-out sequence (02) with the primary backend, logged into the point's run."""
    on = tmp_path / "monitor.yaml"
    on.write_text("monitor: {enabled: true, rate: '10'}\n")
    done = _snakemake("-n", "-p", "--configfile", str(REPO / "configs/demo.yaml"), str(on))
    assert done.returncode == 0, done.stderr + done.stdout
    assert _job_counts(done.stdout)["monitor"] == 2
    shell = [line for line in done.stdout.splitlines() if "slamperf monitor " in line]
    demo = study_config(read_yaml(REPO / "configs/demo.yaml"))
    ids = {p.id for p in wf.plan_study(demo).points}
    assert wargs.monitor_points(demo, wf.plan_study(demo).points) == {}  # off by default
    assert {line.split("--config-hash ")[1].split()[0] for line in shell} == ids
    for line in shell:
        flags = shlex.split(line.split("slamperf monitor", 1)[1].split(">")[0])
        assert flags[flags.index("--backend") + 1] == "orbslam3"
        assert flags[flags.index("--sequence") + 1].endswith("/sequences/02")
        assert flags[flags.index("--rate") + 1] == "10"
        assert flags[flags.index("--vocabulary") + 1] == "results/slam/demo/vocabulary.txt"


def test_lint_clean() -> None:
    done = _snakemake("--lint")
    assert done.returncode == 0, done.stdout + done.stderr
    assert "Lints for" not in done.stdout + done.stderr


def test_missing_kitti_sequences_refused(tmp_path: Path) -> None:
    root = _fake_kitti(tmp_path / "kitti")
    shutil.rmtree(root / "sequences" / "05")
    (root / "poses" / "07.txt").unlink()
    done = _snakemake("-n", "--configfile", "configs/kitti.yaml", "--config", f"kitti_root={root}")
    assert done.returncode != 0
    out = done.stdout + done.stderr
    assert f"{root}/sequences/05/calib.txt" in out and f"{root}/poses/07.txt" in out
    assert "Job stats" not in out
    with pytest.raises(KittiFormatError, match="no sequences/ folder"):
        wf.check_kitti_root(tmp_path, ["00"])


def _demo_variant(tmp_path: Path, change) -> Path:
    data = read_yaml(REPO / "configs/demo.yaml")
    change(data)
    path = tmp_path / "study.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_bad_config_names_the_key_path(tmp_path: Path) -> None:
    path = _demo_variant(tmp_path, lambda d: d["train"].update(epochs=0))
    done = _snakemake("-n", "--configfile", str(path))
    assert done.returncode != 0
    assert f"{path}: train.epochs: 0 is less than the minimum of 1" in done.stdout + done.stderr
    path = _demo_variant(tmp_path, lambda d: d["slam"].update(backend=["orbslam3"]))
    done = _snakemake("-n", "--configfile", str(path))
    assert "slam.backend: unknown key" in done.stdout + done.stderr


def test_grid_duplicates_refused(tmp_path: Path) -> None:
    path = _demo_variant(
        tmp_path, lambda d: d["grid"]["hypotheses"][0]["product"].update({"train.epochs": [1, 1]})
    )
    done = _snakemake("-n", "--configfile", str(path))
    assert done.returncode != 0
    assert re.search(r"duplicate configuration: point 2 .* same config as point 0",
                     done.stdout + done.stderr)  # fmt: skip


def test_grid_may_vary_only_the_split_of_labels(tmp_path: Path) -> None:
    config = study_config(read_yaml(REPO / "configs/demo.yaml"))
    config["grid"] = {"product": {"labels.delta": [1, 2]}}
    with pytest.raises(WorkflowError, match="vary only labels.split"):
        wf.plan_study(config)


def test_resources_scale_per_attempt() -> None:
    config = {"resources": {"default": {"mem_mb": 1000, "runtime": 10},
                            "train": {"mem_mb": 3000, "gpus": 1}}}  # fmt: skip
    train = wf.rule_resources(config, "train")
    assert train == {"mem_mb": 3000, "runtime": 10, "cpus_per_task": 1, "gpus": 1}
    assert wf.rule_resources({}, "slam") == wf.FALLBACK_RESOURCES
    assert [wf.scaled(3000, 1.5, a) for a in (1, 2, 3)] == [3000, 4500, 6750]
    assert wf.scaled(10, 1.5, 2) == 15 and wf.scaled(7, 1.5, 2) == 11


def test_slam_args_and_figures(tmp_path: Path) -> None:
    config = study_config({**read_yaml(REPO / "configs/kitti.yaml"), "kitti_root": "/x"})
    args = wargs.slam_args(config, "orbslam2")
    assert "--runtime podman" in args and "--image localhost/slamperf-orbslam2:latest" in args
    assert "--timeout 14400" in args
    demo = study_config(read_yaml(REPO / "configs/demo.yaml"))
    assert "--option voxel_size=1.0" in wargs.slam_args(demo, "kiss-icp")
    raw = read_yaml(REPO / "configs/demo.yaml")
    frames = raw["data"]["synth"]["frames"]
    assert wargs.synth_args(demo) == f"--sequences 3 --seed 0 --frames {frames}"
    extra = study_config({**raw, "data": {**raw["data"], "synth": {"frames": 9, "workers": 2}}})
    assert wargs.synth_args(extra) == "--sequences 3 --seed 0 --frames 9 --workers 2"
    points = wf.plan_study(demo).points
    # the CE point of the demo feeds the loss curves too (one line each); its final
    # configuration trains every layer (no pretrained weights), not the paper's +conv5
    assert wargs.final_freeze(points) == "all"
    assert wargs.figures_for(points) == ["fig3", "fig4"]
    assert wargs.figures_for(points, final="all") == ["fig3", "fig4", "fig5", "fig6"]
    assert wargs.figures_args(demo, points) == "--only fig3 fig4 fig5 fig6 --final-freeze all"
    root = str(_fake_kitti(tmp_path / "kitti"))
    paper = wf.plan_study({**config, "data": {**config["data"], "kitti_root": root}}, "kitti")
    assert wargs.figures_args(config, paper.points) == (
        "--only fig2 fig3 fig4 fig5 fig6 --where slamperf.split=random"
    )


def test_slam_images_checked_before_any_slam_job(tmp_path: Path) -> None:
    from slamperf.errors import SlamError
    from slamperf.slam.images import check_images
    from slamperf.slam.runtimes import Runtime

    assert check_images(Runtime.NATIVE, {"orbslam2": "whatever"}) == {}
    sif = tmp_path / "orbslam2.sif"
    sif.write_bytes(b"sif")
    assert check_images(Runtime.APPTAINER, {"orbslam2": str(sif)}) == {"orbslam2": str(sif)}
    with pytest.raises(SlamError, match=r"loam: .*missing.sif \(no such .sif file\)"):
        check_images(
            Runtime.APPTAINER, {"orbslam2": str(sif), "loam": str(tmp_path / "missing.sif")}
        )


@pytest.mark.containers
def test_missing_container_image_refused() -> None:
    import os

    from slamperf.errors import SlamError
    from slamperf.slam.images import check_images
    from slamperf.slam.runtimes import Runtime

    base = os.environ["SLAMPERF_BASE_IMAGE"]
    found = check_images(Runtime.PODMAN, {"orbslam2": base})
    assert found["orbslam2"].startswith("sha256:") or len(found["orbslam2"]) >= 12
    with pytest.raises(SlamError, match=r"loam: localhost/slamperf-no-such-image:0"):
        check_images(
            Runtime.PODMAN, {"orbslam2": base, "loam": "localhost/slamperf-no-such-image:0"}
        )


def _demo_plan(change=None) -> wf.Plan:
    config = study_config(read_yaml(REPO / "configs/demo.yaml"))
    if change:
        change(config)
    return wf.plan_study(config)


def test_one_cache_per_table_and_size_set_for_every_point() -> None:
    plan = _demo_plan()
    cache = "results/cache/demo/orbslam3/64x208"
    assert plan.overrides == {"train.cache": cache}
    assert plan.caches == {cache: ("results/labels/demo/orbslam3/table.parquet", "64x208")}
    assert {p.config["train"]["cache"] for p in plan.points} == {cache}
    assert plan.set_flags() == f"'--set=train.cache=\"{cache}\"'"
    # grid expand with the same --set gives the same ids (what the rules expand over)
    assert {p.id for p in plan.points} == {p.id for p in _expanded(plan)}
    off = _demo_plan(lambda c: c["grid"].update(cache=False))
    assert off.overrides == {} and off.caches == {}
    assert all(not p.config["train"].get("cache") for p in off.points)
    assert {p.id for p in off.points}.isdisjoint(p.id for p in plan.points)
    sizes = _demo_plan(lambda c: c["grid"]["hypotheses"][0]["product"].update(
        {"train.model.input_size": [[64, 208], [64, 192]]}))  # fmt: skip
    assert sizes.caches == {} and len(sizes.points) == 4


def test_lidar_points_get_a_lidar_cache_and_its_rule(tmp_path: Path) -> None:
    """train.model.input lidar: no stereo cache (its table may have no images), one lidar
    cache per table x range-image size, built by cache_lidar with --input lidar."""

    def lidar(kind: str):
        return lambda c: c["train"].setdefault("model", {}).update(input=kind)

    cache = "results/cache/demo/orbslam3/lidar-64x1024"
    table = "results/labels/demo/orbslam3/table.parquet"
    plan = _demo_plan(lidar("lidar"))
    assert plan.overrides == {"train.lidar_cache": cache}
    assert plan.caches == {cache: (table, "64x1024")}
    fused = _demo_plan(lidar("stereo+lidar"))
    assert fused.overrides == {"train.cache": "results/cache/demo/orbslam3/64x208",
                               "train.lidar_cache": cache}  # fmt: skip
    moved = _demo_plan(lambda c: (lidar("lidar")(c), c["train"]["model"].update(
        range_image={"fov_up": 2.0})))  # fmt: skip
    assert moved.caches == {}  # the rule passes only the size: no cache for another projection
    extra = tmp_path / "lidar.yaml"
    extra.write_text("train: {model: {input: lidar}}\n")
    done = _snakemake("-n", "-p", "--configfile", "configs/demo.yaml", str(extra))
    assert done.returncode == 0, done.stderr + done.stdout
    assert _job_counts(done.stdout)["cache_lidar"] == 1 and "cache" not in _job_counts(done.stdout)
    assert f"slamperf cache build --input lidar --table {table} --out {cache} --size 64x1024" in (
        done.stdout
    )


def _expanded(plan: wf.Plan):
    """Points as `slamperf grid expand --set ...` writes them (its manifest), via the CLI."""
    import shlex
    import tempfile

    from slamperf.cli import main
    from slamperf.grid.manifest import read_manifest

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "manifest.csv"
        args = ["grid", "expand", "--base", str(REPO / "configs/demo.yaml"),
                *shlex.split(plan.set_flags()), "--out", str(out), "--runs", tmp,
                "--tables", "results/labels/demo"]  # fmt: skip
        assert main(args) == 0
        return read_manifest(out).rows


def test_ambiguous_figure_refused_at_plan_time() -> None:
    def two_final_ce(config) -> None:
        config["grid"]["hypotheses"].append(
            {"name": "longer", "set": {"train.loss.kind": "ce", "train.epochs": 2}}
        )

    points = _demo_plan(two_final_ce).points
    with pytest.raises(WorkflowError, match=r"fig3: grid points 0 \(final\), 2 \(longer\)"):
        wargs.figures_for(points)
    # a grid without any CE run feeds only Figure 5
    emd = _demo_plan(lambda c: c["grid"]["hypotheses"][0]["product"].update(
        {"train.loss.kind": ["emd2"]})).points  # fmt: skip
    assert wargs.figures_for(emd, final=wargs.final_freeze(emd)) == ["fig5"]


def _log_point_run(client, exp_id: str, point) -> None:
    """A FINISHED run tagged as the grid-point training tags this point, with what figures read."""
    import json as json_
    import tempfile

    from slamperf.tracking.runs import KIND_TAG

    run = client.create_run(exp_id, tags={**wargs.point_tags(point), KIND_TAG: "config"})
    rid = run.info.run_id
    for epoch in range(2):
        client.log_metric(rid, "train.loss", 1.0 - 0.1 * epoch, step=epoch)
        client.log_metric(rid, "val.loss", 1.2 - 0.1 * epoch, step=epoch)
    matrix = (np.eye(5) * 0.6 + 0.08).tolist()
    matrices = {f"val.{h}.aggregated_probs": matrix for h in ("t", "r")}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "final.json"
        path.write_text(json_.dumps({"epoch": 1, "matrices": matrices}))
        client.log_artifact(rid, str(path), "matrices")
    client.set_terminated(rid, "FINISHED")


def test_figures_for_agrees_with_the_figure_builder(tmp_path: Path) -> None:
    """The paper grid's runs, as tagged by the grid-point training, feed exactly figures_for's figures."""
    from mlflow import MlflowClient

    from slamperf.errors import TrackingError
    from slamperf.tracking.figures import FIGURES, build_figures
    from slamperf.tracking.store import init_store, sqlite_uri

    config = study_config({**read_yaml(REPO / "configs/kitti.yaml"), "kitti_root": "/x"})
    root = str(_fake_kitti(tmp_path / "kitti"))
    config["data"]["kitti_root"] = root
    paper = wf.plan_study(config).points
    # drop the +conv5 EMD² points: Figure 5 loses its run, the others keep theirs
    kept = [p for p in paper if p.config["train"]["loss"]["kind"] != "emd2"
            or p.config["train"]["freeze"]["schedule"] != "+conv5"]  # fmt: skip
    where = wargs.figure_where(config, kept)
    assert where == {"slamperf.split": "random"}
    expected = wargs.figures_for(kept, where)
    assert expected == ["fig2", "fig3", "fig4", "fig6"]
    store = init_store(sqlite_uri(tmp_path / "mlflow.db"), "fig")
    client = MlflowClient(store.tracking_uri)
    for point in kept:
        _log_point_run(client, store.experiment_id, point)
    built = build_figures(store.tracking_uri, "fig", tmp_path / "out", only=expected, where=where)
    assert {f.name for f in built.files} >= {f"{n}.png" for n in expected}
    assert len(built.data["fig3"]["curves"]) == 4  # one line per freezing configuration
    for name in sorted(set(FIGURES) - set(expected)):
        with pytest.raises(TrackingError, match="no FINISHED run"):
            build_figures(store.tracking_uri, "fig", tmp_path / name, only=[name], where=where)


def test_layered_configfiles_and_config_reach_every_stage_as_one_resolved_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`--configfile demo.yaml overrides.yaml`: every stage gets the merged config.

    grid expand used to get the last file only (no study, slam, ... sections) and failed.
    """
    overrides = tmp_path / "overrides.yaml"
    overrides.write_text("study: {name: layered-test}\ntrain: {epochs: 2}\n")
    layered = ("--configfile", str(REPO / "configs/demo.yaml"), str(overrides))
    work = tmp_path / "work"
    done = _snakemake("-n", "-p", *layered, "--config", "grid={executor: array}", workdir=work)
    assert done.returncode == 0, done.stderr + done.stdout
    resolved = work / "results/config/layered-test.yaml"
    config = read_yaml(resolved)
    demo_batch = read_yaml(REPO / "configs/demo.yaml")["train"]["batch_size"]
    assert config["train"]["epochs"] == 2 and config["train"]["batch_size"] == demo_batch  # both
    assert config["grid"]["executor"] == "array"  # --config, merged into demo.yaml's grid
    assert config["grid"]["hypotheses"][0]["name"] == "final"
    shell = [
        c.split("Shell command: ")[1] for c in done.stdout.splitlines() if "Shell command: " in c
    ]
    commands = [c for c in shell if "label build" in c or "grid expand" in c]
    assert len(commands) == 3  # label build (2 backends) and grid expand
    assert all(" results/config/layered-test.yaml " in c for c in commands)
    assert not any("demo.yaml" in c for c in shell)  # split gets its point's resolved config
    assert not any(str(overrides) in c for c in shell)
    # the grid expand command the rule runs succeeds on that file, with the planner's ids
    (expand,) = (c for c in commands if "grid expand" in c)
    flags = shlex.split(expand.split("slamperf grid expand", 1)[1].split(">")[0])
    out = tmp_path / "manifest.csv"
    flags[flags.index("--out") + 1] = str(out)
    from slamperf.cli import main
    from slamperf.grid.manifest import read_manifest

    monkeypatch.chdir(work)  # the rule's relative paths, as Snakemake runs it
    assert main(["grid", "expand", *flags]) == 0
    rows = read_manifest(out).rows
    plan = wf.plan_study(config)
    assert {r.id for r in rows} == {p.id for p in plan.points} and len(rows) == 2
    assert all(r.load_config()["train"]["epochs"] == 2 for r in rows)


def test_a_bad_value_from_the_command_line_is_blamed_on_it(tmp_path: Path) -> None:
    done = _snakemake("-n", "--configfile", "configs/demo.yaml", "--config", "study={seed: x}")
    out = done.stdout + done.stderr
    assert done.returncode != 0 and "--config: study.seed: 'x' is not of type 'integer'" in out
    assert "demo.yaml: study.seed" not in out
    overrides = tmp_path / "overrides.yaml"
    overrides.write_text("train: {epochs: 0}\n")
    done = _snakemake("-n", "--configfile", "configs/demo.yaml", str(overrides))
    out = done.stdout + done.stderr
    assert f"{overrides}: train.epochs: 0 is less than the minimum of 1" in out


def _id_before_repeats(point) -> str:
    """The id as computed before slam.repeats, labels.aggregate and train.model.input
    existed (demo: K = 5)."""
    import hashlib
    import json

    train = {**point.config["train"], "K": 5}
    assert train.pop("lidar_cache") is None  # train.model.input and its keys: stereo, unhashed
    model = train["model"] = dict(train["model"])
    assert (model.pop("input"), model.pop("range_image")["rows"]) == ("stereo", 64)
    hashed = {**point.config, "train": train}
    hashed["slam"] = {k: v for k, v in hashed["slam"].items() if k != "repeats"}
    hashed["labels"] = {k: v for k, v in hashed["labels"].items() if k != "aggregate"}
    text = json.dumps(hashed, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def test_grid_ids_of_existing_studies_are_unchanged() -> None:
    """A point's id still hashes train.K (= labels.classes), as when the train section named
    the class count too, and not slam.repeats / labels.aggregate at their defaults, as before
    those keys existed, so finished runs are found again; train.K itself is refused."""
    points = _demo_plan().points
    assert [p.id for p in points] == ["76e5cd367375c0ce", "fb1938da43025021"]
    for point in points:
        assert point.id == _id_before_repeats(point)
        assert "K" not in point.config["train"]
    lidar = _demo_plan(lambda c: c["train"].setdefault("model", {}).update(input="lidar"))
    assert not {p.id for p in lidar.points} & {p.id for p in points}
    with pytest.raises(ConfigError, match=r"train.K: not a key; the class count is labels.classes"):
        _demo_plan(lambda c: c["train"].update(K=5))


def test_repeats_one_job_each_and_label_noise(tmp_path: Path) -> None:
    """slam.repeats: 3 gives 3 slam jobs per sequence x backend into r1..r3, a label_noise job
    per backend, and (labels.aggregate: median) a label build over every repeat."""
    three, median = tmp_path / "three.yaml", tmp_path / "median.yaml"
    three.write_text("slam: {repeats: 3}\n")
    median.write_text("labels: {aggregate: median}\n")
    done = _snakemake("-n", "-p", "--configfile", "configs/demo.yaml", str(three), str(median))
    assert done.returncode == 0, done.stderr + done.stdout
    counts = _job_counts(done.stdout)
    assert counts["slam"] == 18 and counts["label_noise"] == 2 and counts["label"] == 2
    out = done.stdout
    assert "--out results/slam/demo/orbslam3/02/r3 " in out and "--seed 2 --repeat 3" in out
    assert "--run 02=results/slam/demo/kiss-icp/02/r3" in out
    noise = [line for line in out.splitlines() if "slamperf label noise" in line]
    assert len(noise) == 2 and all(line.count("--run ") == 9 for line in noise)
    # each training waits for its labels' noise, which it logs with the label set
    jobs = re.split(r"\n(?=(?:local)?rule \w+:)", out)
    train = [job for job in jobs if job.startswith("rule train:")]
    assert len(train) == 2 and all("results/labels/demo/orbslam3/noise.json" in j for j in train)
    first = _snakemake("-n", "-p", "--configfile", "configs/demo.yaml", str(three))  # from r1
    build = [line for line in first.stdout.splitlines() if "slamperf label build" in line]
    assert build and all(line.count("--run ") == 3 and "/r1 " in line for line in build)
    assert "/r2" not in " ".join(build)


def test_repeats_and_aggregate_defaults_keep_point_ids() -> None:
    """slam.repeats: 1 and labels.aggregate: first, spelled out or left to the schema, hash as
    configs did before the keys existed; other values give other ids."""
    plain = _demo_plan()
    assert plain.repeats == 1 and plain.aggregate == "first"
    assert all(p.config["slam"]["repeats"] == 1 for p in plain.points)
    spelled = _demo_plan(
        lambda c: (c["slam"].update(repeats=1), c["labels"].update(aggregate="first"))
    )
    assert [p.id for p in spelled.points] == [p.id for p in plain.points]
    three = _demo_plan(lambda c: c["slam"].update(repeats=3))
    assert not {p.id for p in three.points} & {p.id for p in plain.points}
    assert three.slam_runs("kiss-icp", "01") == [
        f"results/slam/demo/kiss-icp/01/r{k}" for k in (1, 2, 3)
    ]
    assert plain.slam_runs("kiss-icp", "01") == ["results/slam/demo/kiss-icp/01"]


def test_evidence_study_plans(tmp_path: Path) -> None:
    """configs/evidence.yaml: 6 sequences x {orbslam3, kiss-icp, orbslam2} x 3 repeats, each
    backend's label noise, 6 loso folds x 3 seeds with baselines on orbslam3's labels,
    evaluated, and the evidence figures (not the paper's, which its one freezing schedule
    could not feed); ORB-SLAM2 in podman beside the two native systems, its image checked
    on its own; the CI override (run end to end by tests/test_evidence_study.py) plans it at
    2 sequences x the two native backends x 2 repeats, one seed per fold, a smaller input."""
    done = _snakemake("-n", "-p", "--configfile", "configs/evidence.yaml")
    assert done.returncode == 0, done.stderr + done.stdout
    counts = _job_counts(done.stdout)
    assert {k: counts[k] for k in ("slam", "label_noise", "train", "evaluate", "figures")} == {
        "slam": 54, "label_noise": 3, "train": 18, "evaluate": 18, "figures": 1}  # fmt: skip
    runs = [shlex.split(line.split("slamperf slam run ", 1)[1].split(">")[0])
            for line in done.stdout.splitlines() if "slamperf slam run " in line]  # fmt: skip
    flags = {}
    for argv in runs:
        pairs = dict(zip(argv[::2], argv[1::2], strict=False))
        flags.setdefault(pairs["--backend"], set()).add(
            (pairs["--runtime"], pairs["--min-coverage"])
        )
    assert flags == {"orbslam3": {("native", "0.5")}, "kiss-icp": {("native", "0.5")},
                     "orbslam2": {("podman", "0.1")}}  # fmt: skip
    assert len(runs) == 54
    checks = sorted(
        " ".join(shlex.split(line.split("slamperf slam images", 1)[1].split(">")[0]))
        for line in done.stdout.splitlines()
        if "slamperf slam images" in line
    )
    assert checks == [
        "--runtime native --out results/slam/evidence/images.json",
        "--runtime podman --out results/slam/evidence/images-podman.json",
    ]
    figures = [line for line in done.stdout.splitlines() if "slamperf figures" in line]
    # the ceilings of the label sets no point trains on join the evidence table
    assert len(figures) == 1 and figures[0].rstrip().endswith(
        "--kind evidence --noise kiss-icp=results/labels/evidence/kiss-icp/noise.json"
        " --noise orbslam2=results/labels/evidence/orbslam2/noise.json"
        " > results/logs/evidence/figures.log 2>&1"
    )
    config = study_config(read_yaml(REPO / "configs/evidence.yaml"))
    points = wf.plan_study(config).points
    assert sorted((p.config["train"]["fold"], p.config["train"]["seed"]) for p in points) == [
        (f, s) for f in range(6) for s in range(3)
    ]
    assert {p.config["labels"]["split"]["kind"] for p in points} == {"loso"}
    assert all(p.config["train"]["baselines"] for p in points)
    assert config["slam"]["repeats"] == 3 and config["slam"]["backends"][0] == "orbslam3"
    ci = _snakemake("-n", "-p", "--configfile", "configs/evidence.yaml", "configs/evidence-ci.yaml")
    assert ci.returncode == 0, ci.stderr + ci.stdout
    counts = _job_counts(ci.stdout)
    assert {k: counts[k] for k in ("slam", "label_noise", "train", "evaluate", "figures")} == {
        "slam": 8, "label_noise": 2, "train": 2, "evaluate": 2, "figures": 1}  # fmt: skip
    assert "--frames 30" in ci.stdout and "--size 64x64" in ci.stdout
    assert "--kind evidence" in ci.stdout


def test_slam_runtime_one_for_all_or_one_per_backend() -> None:
    """slam.runtime (and timeout_s, cpus, memory, min_coverage) is one value for every backend
    or a mapping backend -> value that gives each of slam.backends one: ORB-SLAM3 native beside
    ORB-SLAM2 in podman. The one-value form keeps the config and every point id it had."""
    from slamperf.errors import SlamError

    raw = read_yaml(REPO / "configs/evidence.yaml")

    def slam(**change: object) -> dict:
        return {**raw, "slam": {**raw["slam"], **change}}

    # evidence.yaml as it was before ORB-SLAM2 joined it: its point ids, as main computed them
    before = study_config(slam(backends=["orbslam3", "kiss-icp"], runtime="native",
                               min_coverage=0.5))  # fmt: skip
    assert before["slam"]["runtime"] == "native"  # kept as spelled: hashed as before
    assert [p.id for p in wf.plan_study(before).points][:3] == [
        "74fa9db346c00c19", "a9f4d74c0fdcf36c", "440bf80587997bad"]  # fmt: skip
    plan = wf.plan_study(study_config(raw))
    assert plan.runtimes == {"orbslam3": "native", "kiss-icp": "native", "orbslam2": "podman"}
    assert plan.image_checks == {
        "results/slam/evidence/images.json": ("native", ["orbslam3", "kiss-icp"]),
        "results/slam/evidence/images-podman.json": ("podman", ["orbslam2"]),
    }
    assert wf.plan_study(before).image_checks == {
        "results/slam/evidence/images.json": ("native", ["orbslam3", "kiss-icp"])
    }
    mixed = study_config(slam(timeout_s={"orbslam3": 60, "kiss-icp": 70, "orbslam2": 80},
                              image={"orbslam2": "my/orbslam2:1"}))  # fmt: skip
    o2, o3 = (shlex.split(wargs.slam_args(mixed, b)) for b in ("orbslam2", "orbslam3"))
    assert o2[o2.index("--runtime") + 1] == "podman" and o2[o2.index("--timeout") + 1] == "80"
    assert o2[o2.index("--image") + 1] == "my/orbslam2:1"
    assert o3[o3.index("--runtime") + 1] == "native" and o3[o3.index("--timeout") + 1] == "60"
    assert wargs.images_args(mixed, ["orbslam2"]) == "--image orbslam2=my/orbslam2:1"
    assert wargs.images_args(mixed, ["orbslam3", "kiss-icp"]) == ""
    refused = {
        "runtime": {"orbslam3": "native", "kiss-icp": "native"},  # orbslam2 has none
        "min_coverage": {"orbslam3": 0.5, "orbslam2": 0.1},
    }
    for key, value in refused.items():
        missing = rf"config: slam\.{key}\.\w[\w-]*: missing; a mapping gives every backend"
        with pytest.raises(SlamError, match=missing):
            wf.plan_study(study_config(slam(**{key: value})))
    unknown = {**raw["slam"]["runtime"], "orbslam4": "native"}
    with pytest.raises(SlamError, match=r"slam\.runtime\.orbslam4: not a SLAM backend; known: "):
        wf.plan_study(study_config(slam(runtime=unknown)))
    typo = {**raw["slam"]["runtime"], "orbslam2": "podmn"}
    with pytest.raises(ConfigError, match=r"slam\.runtime\.orbslam2: 'podmn' is not one of "
                       r"\['native', 'docker', 'podman', 'apptainer'\]$"):  # fmt: skip
        study_config(slam(runtime=typo))
    with pytest.raises(ConfigError, match=r"slam\.runtime: 'nativ' is not one of \['native'"):
        study_config(slam(runtime="nativ"))
    native = {**raw["slam"]["runtime"], "orbslam2": "native"}
    with pytest.raises(SlamError, match=r"slam\.runtime\.orbslam2: native, but orbslam2 runs "
                       "only in a container; expected one of docker, podman, apptainer"):  # fmt: skip
        wf.plan_study(study_config(slam(runtime=native)))
    with pytest.raises(SlamError, match=r"slam\.runtime: native, but orbslam2 runs only"):
        wf.plan_study(study_config(slam(runtime="native")))


def test_figures_kind_chooses_the_figures_and_keeps_point_ids() -> None:
    """figures.kind: evidence asks for the evidence figures of any grid (the demo's too) and
    hashes no differently: the section says what to draw, not what to train."""
    raw = read_yaml(REPO / "configs/demo.yaml")
    paper = wf.plan_study(study_config(raw))
    evidence = study_config({**raw, "figures": {"kind": "evidence"}})
    assert [p.id for p in wf.plan_study(evidence).points] == [p.id for p in paper.points]
    assert wargs.figures_args(evidence, paper.points) == "--kind evidence"
    spelled = study_config({**raw, "figures": {"kind": "paper"}})
    assert wargs.figures_args(spelled, paper.points) == wargs.figures_args(
        study_config(raw), paper.points
    )
    with pytest.raises(ConfigError, match="figures.kind"):
        study_config({**raw, "figures": {"kind": "posters"}})


def test_a_training_change_keeps_the_world_and_a_data_change_remakes_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Changing train.epochs must not re-synthesise (and so rerun every SLAM job); changing the
    world's own settings must. The world was once an input's child of the whole study config."""
    # the synth job runs `slamperf`: this interpreter's, whether or not its bin is on PATH
    monkeypatch.setenv("PATH", f"{SNAKEMAKE.parent}{os.pathsep}{os.environ.get('PATH', '')}")
    tiny = tmp_path / "tiny.yaml"
    tiny.write_text('study: {name: rerun-test}\ndata: {sequences: ["00"], synth: {frames: 6}}\n')
    work, layered = tmp_path / "work", ("--configfile", "configs/demo.yaml", str(tiny))
    made = _snakemake("--cores", "1", "--until", "synth", *layered, workdir=work)
    assert made.returncode == 0, made.stderr + made.stdout
    world = work / "results/data/rerun-test/sequences/00"
    assert len(list((world / "image_0").iterdir())) == 6
    longer = tmp_path / "longer.yaml"
    longer.write_text("train: {epochs: 3}\n")
    epochs = _snakemake("-n", "--until", "synth", *layered, str(longer), workdir=work)
    assert epochs.returncode == 0, epochs.stderr + epochs.stdout
    assert "synth" not in _job_counts(epochs.stdout), epochs.stdout
    more = tmp_path / "more.yaml"
    more.write_text("data: {synth: {frames: 7}}\n")
    frames = _snakemake("-n", "--until", "synth", *layered, str(more), workdir=work)
    assert frames.returncode == 0, frames.stderr + frames.stdout
    assert _job_counts(frames.stdout).get("synth") == 1, frames.stdout
