"""Output-path safety over every subcommand, generated from the command registry.

Every leaf command of ``slamperf.cli.COMMANDS`` is walked from its real parser: a command or
flag that ``slamperf.command_paths.COMMAND_PATHS`` does not classify fails the completeness
test, and each classified output flag gets the refusal cases below (output is / lies inside /
contains an input; an existing output of another kind; a parent that is a file) through the
real ``slamperf.cli.main``, with the existing files compared byte for byte afterwards.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import sqlite3
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from slam_scene import write_sequence

from slamperf import kitti
from slamperf.cli import COMMANDS, build_parser, main
from slamperf.command_paths import COMMAND_PATHS, leaf
from slamperf.errors import OutputError
from slamperf.outputs import KINDS

#: a value for every required non-path flag (what a user would type)
SAMPLES = {
    "backend": "replay", "size": "64x208", "format": "onnx", "experiment": "study",
    "experiment_id": "1", "study": "demo", "tracking_uri": "sqlite:///x.db", "runtime": "native",
    "arch": "alexnet",
}  # fmt: skip
_IGNORED = {"help", "version", "verbose", "func"}


def _leaves() -> list[tuple[str, argparse.ArgumentParser]]:
    found = []

    def walk(name: str, parser: argparse.ArgumentParser) -> None:
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        if not subs:
            found.append((name, parser))
            return
        for choice, child in subs[0].choices.items():
            walk(f"{name} {choice}".strip(), child)

    for command in COMMANDS:
        sub = next(a for a in build_parser([command])._actions if a.dest == "command")
        walk(command, sub.choices[command])
    return found


LEAVES = dict(_leaves())


def _retired(dest: str) -> bool:
    """A retired spelling (slamperf.flags): refused with a hint, its value never used."""
    return dest.startswith("retired_")


def _dests(parser: argparse.ArgumentParser) -> set[str]:
    return {a.dest for a in parser._actions if a.dest not in _IGNORED and not _retired(a.dest)}


def test_every_command_and_flag_is_classified() -> None:
    assert set(LEAVES) == set(COMMAND_PATHS), "add the command to slamperf/command_paths.py"
    for name, parser in LEAVES.items():
        spec = COMMAND_PATHS[name]
        assert _dests(parser) == spec.dests, f"{name}: classify its flags in COMMAND_PATHS"
        assert not (set(spec.inputs) & set(spec.outputs)), name
        assert all(kind in KINDS for kind in spec.outputs.values()), name


def _action(name: str, dest: str) -> argparse.Action:
    return next(a for a in LEAVES[name]._actions if a.dest == dest)


#: path flags whose value is ``KEY=PATH``, with a key
KEYED = {"run": "00", "noise": "kiss-icp"}


def _argv(
    name: str, tmp: Path, given: dict[str, str], stores: dict[str, str] | None = None
) -> list[str]:
    """A command line for ``name``: ``given`` flags, then every other required one and every
    store flag (``stores``: URIs for them, else a fresh path in ``tmp``)."""
    spec = COMMAND_PATHS[name]
    stores = stores or {}
    argv, positional = name.split(), []
    for action in LEAVES[name]._actions:
        dest = action.dest
        wanted = dest in given or dest in spec.stores or action.required
        if dest in _IGNORED or _retired(dest) or not (wanted or not action.option_strings):
            continue
        if dest in given:
            value = given[dest]
        elif dest in spec.values:
            value = SAMPLES[dest]
            if action.choices and value not in action.choices:  # monitor has no replay
                value = next(iter(action.choices))
        elif dest in spec.stores:  # also when optional: never the checkout's default store
            value = stores.get(dest, f"sqlite:///{tmp / f'store_{dest}.db'}")
        else:
            value = str(tmp / f"path_{dest}")
        if dest in KEYED:  # label build --run SEQ=DIR, figures --noise BACKEND=FILE
            value = f"{KEYED[dest]}={value}"
        if action.option_strings:
            argv += [action.option_strings[0], value]
        else:
            positional.append(value)
    return argv + positional


def _as_value(name: str, dest: str, path: Path) -> str:
    return f"sqlite:///{path}" if dest in COMMAND_PATHS[name].stores else str(path)


def _pairs() -> list[tuple[str, str, str]]:
    """(command, output dest, input dest) for every output and input of every command."""
    pairs = []
    for name, spec in COMMAND_PATHS.items():
        outs = [*spec.outputs, *(d for d, s in spec.stores.items() if s.creates)]
        ins = [*spec.inputs, *(d for d, s in spec.stores.items() if not s.creates)]
        pairs += [(name, o, i) for o in outs for i in ins]
    return pairs


def _digest(path: Path) -> str:
    if path.is_file():
        return hashlib.sha256(path.read_bytes()).hexdigest()
    return "\n".join(f"{p.relative_to(path)} {_digest(p)}" for p in sorted(path.rglob("*")))


def _refused(argv: list[str], capsys: pytest.CaptureFixture[str], *names: object) -> str:
    assert main(argv) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1, lines
    for name in names:
        assert str(name) in lines[0], lines[0]
    return lines[0]


@pytest.mark.parametrize("relation", ["is", "lies inside", "contains"])
@pytest.mark.parametrize(("name", "out", "inp"), _pairs())
def test_an_output_may_not_be_contain_or_lie_inside_an_input(
    name: str, out: str, inp: str, relation: str, tmp_path: Path, capsys
) -> None:
    if relation == "is":
        in_path = out_path = tmp_path / "data"
        in_path.write_text("{}\n")
    elif relation == "lies inside":
        in_path = tmp_path / "data"
        in_path.mkdir()
        (in_path / "keep.txt").write_text("mine\n")
        out_path = in_path / "out"
    else:
        out_path = tmp_path / "data"
        out_path.mkdir()
        in_path = out_path / "input.txt"
        in_path.write_text("{}\n")
    before = _digest(tmp_path)
    argv = _argv(name, tmp_path, {out: _as_value(name, out, out_path),
                                  inp: _as_value(name, inp, in_path)})  # fmt: skip
    line = _refused(argv, capsys, out_path, in_path, relation)
    assert line.startswith(f"slamperf {name.split()[0]}: error: output ")
    assert _digest(tmp_path) == before


def _outputs() -> list[tuple[str, str, str]]:
    found = []
    for name, spec in COMMAND_PATHS.items():
        found += [(name, dest, kind) for dest, kind in spec.outputs.items()]
        found += [(name, d, "MLflow SQLite store") for d, s in spec.stores.items() if s.creates]
    return found


def _user_file(path: Path) -> None:
    path.write_bytes(b"\x00\x01 a user's binary file\n")


def _user_folder(path: Path) -> None:
    path.mkdir()
    (path / "thesis.tex").write_text("\\documentclass{article}\n")


@pytest.mark.parametrize("existing", ["of the other type", "of the same type, not slamperf's"])
@pytest.mark.parametrize(("name", "out", "kind"), _outputs())
def test_an_existing_output_not_of_its_kind_is_refused_and_kept(
    name: str, out: str, kind: str, existing: str, tmp_path: Path, capsys
) -> None:
    """A file where a directory goes and the reverse; a user's own file or folder."""
    target = tmp_path / "existing"
    same_type = existing != "of the other type"
    (_user_folder if KINDS[kind].directory == same_type else _user_file)(target)
    before = _digest(tmp_path)
    _refused(_argv(name, tmp_path, {out: _as_value(name, out, target)}), capsys, target)
    assert _digest(tmp_path) == before


@pytest.mark.parametrize(("name", "out", "kind"), _outputs())
def test_an_output_under_a_file_is_refused_before_any_work(
    name: str, out: str, kind: str, tmp_path: Path, capsys
) -> None:
    parent = tmp_path / "file.txt"
    parent.write_text("x\n")
    target = parent / "out"
    _refused(_argv(name, tmp_path, {out: _as_value(name, out, target)}), capsys, parent)


def _torch_zip(path: Path, names: list[str]) -> None:
    with zipfile.ZipFile(path, "w") as zf:
        for name in names:
            zf.writestr(name, b"")


def _mlflow_store(path: Path) -> None:
    assert (
        main(["mlflow", "init", "--tracking-uri", f"sqlite:///{path}", "--experiment", "study"])
        == 0
    )


#: one existing output of each kind, as the stage that makes it lays it out (docs/design.md)
MAKERS = {
    "rpe CSV": lambda p: p.write_text("frame,rpe_t,rpe_r\n0,0.1,0.2\n"),
    "label table": lambda p: p.write_text("sequence,frame,timestamp,rpe_t\n00,0,0.0,0.1\n"),
    "label sidecar": lambda p: p.write_text('{"split": {}}\n'),
    "label noise report": lambda p: p.write_text('{"repeats": 2, "sequences": {}, "all": {}}\n'),
    "label noise table": lambda p: p.write_text("sequence,frame,labelled,rpe_t_r1\n00,0,2,0.1\n"),
    "prediction table": lambda p: p.write_text("frame,timestamp,latency_ms\n0,0.0,1.5\n"),
    "grid manifest": lambda p: p.write_text("index,id,hypothesis,config,run_dir\n"),
    "DBoW2 vocabulary": lambda p: p.write_text("10 3 0 0\n"),
    "model export": lambda p: _torch_zip(p, ["m/code/__torch__.py", "m/data.pkl"]),
    "export summary JSON": lambda p: p.write_text(
        '{"model": "m.onnx", "format": "onnx", "precision": "int8", "quantization": {}}\n'
    ),
    "training checkpoint": lambda p: _torch_zip(p, ["checkpoint/data.pkl"]),
    "image check JSON": lambda p: p.write_text('{"kiss-icp": "sha256:ab"}\n'),
    "grid summary JSON": lambda p: p.write_text(
        '{"manifest": "m.csv", "job_id": "12", "submitted": [0], "already_done": [], '
        '"failed": [], "parent_run_id": null}\n'),
    "study summary": lambda p: p.write_text("study demo: done\n"),
    "MLflow SQLite store": _mlflow_store,
    "KITTI sequence": lambda p: (p.mkdir(), (p / "image_0").mkdir(), (p / "times.txt").touch()),
    "sequence root": lambda p: (p.mkdir(), (p / "sequences").mkdir()),
    "SLAM run": lambda p: (p.mkdir(), (p / "run.json").write_text("{}\n")),
    "preprocessing cache": lambda p: ((p / "00").mkdir(parents=True),
                                      (p / "00" / "manifest.json").write_text("{}\n")),
    "training run": lambda p: (p.mkdir(), (p / "history.jsonl").write_text("")),
    "evaluation": lambda p: (p.mkdir(), (p / "evaluation.json").write_text("{}\n")),
    "monitor run": lambda p: (p.mkdir(), (p / "stream.csv").write_text("frame,stamp\n")),
    "label plots": lambda p: (p.mkdir(), (p / "table_errors.png").write_bytes(b"png")),
    "figures": lambda p: (p.mkdir(), (p / "results.csv").write_text("run\n")),
    "grid logs": lambda p: (p.mkdir(), (p / "12_0.out").write_text("")),
    "artifact store": lambda p: (p.mkdir(), (p / "1").mkdir()),
}  # fmt: skip


def test_every_kind_has_an_example_that_it_and_only_it_recognises(tmp_path: Path) -> None:
    assert set(MAKERS) == set(KINDS)
    for i, (name, make) in enumerate(MAKERS.items()):
        path = tmp_path / str(i)
        make(path)
        assert KINDS[name].recognise(path), name
        others = [k for k, kind in KINDS.items()
                  if k != name and kind.directory == path.is_dir() and kind.recognise(path)]  # fmt: skip
        assert others in ([], ["artifact store"]), (name, others)


@pytest.fixture(scope="module")
def store_uri(tmp_path_factory: pytest.TempPathFactory) -> str:
    db = tmp_path_factory.mktemp("store") / "mlflow.db"
    _mlflow_store(db)
    return f"sqlite:///{db}"


@pytest.mark.parametrize(("name", "out", "kind"), _outputs())
def test_a_previous_output_of_the_same_kind_may_be_replaced(
    name: str, out: str, kind: str, tmp_path: Path, store_uri: str
) -> None:
    from slamperf.command_paths import check_command

    target = tmp_path / "previous"
    MAKERS[kind](target)
    reads = {d: store_uri for d, s in COMMAND_PATHS[name].stores.items() if not s.creates}
    argv = _argv(name, tmp_path, {out: _as_value(name, out, target)}, reads)
    if KINDS[kind].reuse_flag:
        argv.insert(len(name.split()), f"--{KINDS[kind].reuse_flag}")
    parser = build_parser(argv)
    check_command(parser, parser.parse_args(argv))  # raises when refused


def test_a_training_run_continues_only_with_resume(tmp_path: Path, capsys) -> None:
    run = tmp_path / "run"
    MAKERS["training run"](run)
    line = _refused(["train", "--out", str(run), "--table", "t.csv"], capsys, run, "--resume")
    assert "training run directory" in line


def test_export_over_a_checkpoint_names_it(tmp_path: Path, capsys) -> None:
    import torch

    ckpt = tmp_path / "checkpoint.pt"
    torch.save({"model": {"w": torch.zeros(2)}}, ckpt)  # torch's own format, not a test stub
    before = ckpt.read_bytes()
    run = tmp_path / "run"
    run.mkdir()
    argv = ["export", "--model", str(run), "--format", "torchscript", "--out", str(ckpt)]
    line = _refused(argv, capsys, ckpt)
    assert "is a training checkpoint file" in line and "model export file" in line
    assert ckpt.read_bytes() == before


def test_real_exports_and_checkpoints_are_told_apart(tmp_path: Path) -> None:
    """Files written by torch and onnx themselves, not by slamperf's own code."""
    import onnx
    import torch

    scripted, onnx_file, ckpt = tmp_path / "m.ts", tmp_path / "m.onnx", tmp_path / "c.pt"
    torch.jit.save(torch.jit.script(torch.nn.Linear(2, 1)), scripted)
    node = onnx.helper.make_node("Identity", ["x"], ["y"])
    value = onnx.helper.make_tensor_value_info
    graph = onnx.helper.make_graph([node], "g", [value("x", onnx.TensorProto.FLOAT, [1])],
                                   [value("y", onnx.TensorProto.FLOAT, [1])])  # fmt: skip
    onnx.save(onnx.helper.make_model(graph), onnx_file)
    torch.save({"model": torch.nn.Linear(2, 1).state_dict()}, ckpt)
    export, checkpoint = KINDS["model export"], KINDS["training checkpoint"]
    assert export.recognise(scripted) and export.recognise(onnx_file)
    assert not checkpoint.recognise(scripted) and not checkpoint.recognise(onnx_file)
    assert checkpoint.recognise(ckpt) and not export.recognise(ckpt)


def _poses(n: int) -> np.ndarray:
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 2, 3] = np.arange(n) * 1.0
    return poses


def test_label_rpe_over_its_estimate_keeps_it(tmp_path: Path, capsys) -> None:
    """The issue's first case: ``label rpe GT EST --out EST`` overwrote the estimate."""
    gt, est = tmp_path / "gt.txt", tmp_path / "est.txt"
    kitti.write_poses(gt, _poses(12))
    drift = _poses(12)
    drift[:, 2, 3] *= 1.01
    kitti.write_poses(est, drift)
    before = est.read_bytes()
    _refused(["label", "rpe", str(gt), str(est), "--out", str(est)], capsys, est, "is input")
    assert est.read_bytes() == before
    out = tmp_path / "rpe.csv"
    for _ in range(2):  # the real output, then the same again over it (idempotent)
        assert main(["label", "rpe", str(gt), str(est), "--out", str(out)]) == 0
        assert out.read_text().splitlines()[0] == "frame,rpe_t,rpe_r"
    capsys.readouterr()


def test_slam_run_over_a_file_or_a_sequence_keeps_it(tmp_path: Path, capsys) -> None:
    """The issue's second case: ``slam run --out FILE`` replaced the file with a run."""
    seq = write_sequence(tmp_path / "root", 4)
    traj = tmp_path / "traj.txt"
    kitti.write_poses(traj, _poses(4))
    base = ["slam", "run", "--backend", "replay", "--sequence", str(seq), "--trajectory", str(traj)]
    notes = tmp_path / "notes.txt"
    notes.write_text("mine\n")
    _refused([*base, "--out", str(notes)], capsys, notes, "is a file")
    assert notes.read_text() == "mine\n"
    other = write_sequence(tmp_path / "root", 4, seq="01")
    line = _refused([*base, "--out", str(other)], capsys, other)
    assert "KITTI sequence directory" in line and "SLAM run directory" in line
    run = tmp_path / "run"
    for _ in range(2):  # a run, then the same run again over it
        assert main([*base, "--out", str(run)]) == 0
        assert (run / "run.json").is_file()
    capsys.readouterr()


@pytest.mark.parametrize("command", ["figures", "evaluate", "mlflow merge"])
def test_read_only_commands_never_create_a_store(command: str, tmp_path: Path, capsys) -> None:
    db = tmp_path / "missing.db"
    uri = f"sqlite:///{db}"
    argv = {
        "figures": ["figures", "--experiment", "s", "--out", str(tmp_path / "f"), "--tracking-uri", uri],
        "evaluate": ["evaluate", str(tmp_path / "run"), "--out", str(tmp_path / "e"),
                     "--tracking-uri", uri, "--experiment", "s"],
        "mlflow merge": ["mlflow", "merge", str(db), "--into", str(tmp_path / "into.db")],
    }[command]  # fmt: skip
    _refused(argv, capsys, db, "no MLflow store")
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def _foreign_sqlite(path: Path) -> None:
    with sqlite3.connect(path) as db:
        db.execute("CREATE TABLE photos (id INTEGER)")


@pytest.mark.parametrize(
    "make",
    [lambda p: p.write_bytes(b"SQLite format 3\x00" + bytes(range(256)) * 8), _foreign_sqlite,
     lambda p: p.write_text("not a database\n")],
    ids=["corrupt", "foreign-sqlite", "text"],
)  # fmt: skip
@pytest.mark.parametrize("command", ["figures", "mlflow init", "mlflow merge"])
def test_a_file_that_is_not_an_mlflow_store_is_one_line(
    command: str, make, tmp_path: Path, capsys
) -> None:
    db = tmp_path / "store.db"
    make(db)
    before = db.read_bytes()
    uri = f"sqlite:///{db}"
    argv = {
        "figures": [
            "figures",
            "--experiment",
            "s",
            "--out",
            str(tmp_path / "f"),
            "--tracking-uri",
            uri,
        ],
        "mlflow init": ["mlflow", "init", "--tracking-uri", uri, "--experiment", "s"],
        "mlflow merge": ["mlflow", "merge", str(db), "--into", str(tmp_path / "into.db")],
    }[command]
    _refused(argv, capsys, db)
    assert db.read_bytes() == before


def test_unknown_uri_scheme_is_one_line(capsys) -> None:
    _refused(
        ["mlflow", "init", "--tracking-uri", "foo://bar", "--experiment", "s"], capsys, "foo://bar"
    )


def _cli(*argv: str, **env: str) -> subprocess.CompletedProcess[str]:
    """The real ``slamperf`` process: its whole stderr, MLflow's own log handlers included."""
    return subprocess.run([sys.executable, "-m", "slamperf.cli", *argv], capture_output=True,
                          text=True, timeout=300, env={**os.environ, **env})  # fmt: skip


def _one_error_line(proc: subprocess.CompletedProcess[str], *names: str) -> None:
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr and " ERROR " not in proc.stderr, proc.stderr
    errors = [line for line in proc.stderr.splitlines() if ": error: " in line]
    assert len(errors) == 1 and errors[0] == proc.stderr.strip().splitlines()[-1], proc.stderr
    for name in names:
        assert name in errors[0], errors[0]


def test_a_store_that_fails_inside_mlflow_is_one_line(tmp_path: Path) -> None:
    """A real store that lost a table: MLflow opens it, its query fails."""
    db = tmp_path / "mlflow.db"
    _mlflow_store(db)
    with sqlite3.connect(db) as con:
        con.execute("DROP TABLE experiment_tags")
    proc = _cli("figures", "--experiment", "study", "--out", str(tmp_path / "f"),
                "--tracking-uri", f"sqlite:///{db}")  # fmt: skip
    _one_error_line(proc, f"tracking store sqlite:///{db}", "no such table: experiment_tags")


def test_an_unreachable_server_is_one_line(tmp_path: Path) -> None:
    proc = _cli("figures", "--experiment", "s", "--out", str(tmp_path / "f"), "--tracking-uri",
                "http://127.0.0.1:9", MLFLOW_HTTP_REQUEST_MAX_RETRIES="0",
                MLFLOW_HTTP_REQUEST_TIMEOUT="5")  # fmt: skip
    _one_error_line(proc, "tracking store http://127.0.0.1:9", "Connection refused")
    assert not (tmp_path / "f").exists()


def test_leaf_names_the_command_as_typed() -> None:
    parser = build_parser(["label", "rpe"])
    args = parser.parse_args(["label", "rpe", "a", "b", "--out", "c"])
    assert leaf(parser, args)[0] == "label rpe"


def _numeric(parser: argparse.ArgumentParser) -> list[argparse.Action]:
    return [a for a in parser._actions if getattr(a.type, "__name__", "") in ("int", "float")]


def test_every_numeric_flag_has_a_range_the_parser_checks() -> None:
    for name, parser in LEAVES.items():
        bounds = COMMAND_PATHS[name].bounds
        assert {a.dest for a in _numeric(parser)} == set(bounds), f"{name}: give every bound"
        assert all(a.type not in (int, float) for a in _numeric(parser)), name


def _bound_cases() -> list[tuple[str, str, str, bool]]:
    cases = []
    for name, spec in COMMAND_PATHS.items():
        for dest, bound in spec.bounds.items():
            action = next((a for a in LEAVES[name]._actions if a.dest == dest), None)
            if action is None:  # test_every_numeric_flag_has_a_range... names it
                continue
            step = 1 if action.type.__name__ == "int" else 1e-3
            cases.append((name, dest, f"{bound.low:g}", not bound.open_low))
            cases.append((name, dest, f"{bound.low - step:g}", False))
            cases.append((name, dest, "nan", False))
            if bound.high is not None:
                cases += [(name, dest, f"{bound.high:g}", True),
                          (name, dest, f"{bound.high + step:g}", False)]  # fmt: skip
    return cases


@pytest.mark.parametrize(("name", "dest", "value", "ok"), _bound_cases())
def test_numbers_out_of_range_are_one_line_usage_errors(
    name: str, dest: str, value: str, ok: bool, tmp_path: Path, capsys
) -> None:
    argv = _argv(name, tmp_path, {dest: value})
    parser = build_parser(argv)
    if ok:
        assert getattr(parser.parse_args(argv), dest) == float(value)
        return
    with pytest.raises(SystemExit) as exc:
        parser.parse_args(argv)
    assert exc.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    flag = _action(name, dest).option_strings[0]
    assert len(lines) == 1 and f"argument {flag}: " in lines[0] and value in lines[0], lines


def test_grid_submit_logs_beside_the_workflows_own_logs(tmp_path: Path) -> None:
    """The workflow's rules log into the folder the array's SLURM logs go (grid.smk)."""
    from slamperf.command_paths import check_command

    logs = tmp_path / "logs" / "grid"
    logs.mkdir(parents=True)
    for name in ("expand.log", "launch.log", "submit.log"):
        (logs / name).write_text("")
    argv = ["grid", "submit", str(tmp_path / "manifest.csv"), "--log-dir", str(logs)]
    parser = build_parser(argv)
    check_command(parser, parser.parse_args(argv))  # raises when refused
    (logs / "notes.md").write_text("mine\n")
    with pytest.raises(OutputError, match="not a grid logs directory made by slamperf"):
        check_command(parser, parser.parse_args(argv))
