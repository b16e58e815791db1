"""The top-level CLI: every registered subcommand answers --help, lazily."""

from __future__ import annotations

import subprocess
import sys

import pytest

from slamperf.cli import COMMANDS, build_parser, main


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_every_subcommand_help(command: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main([command, "--help"])
    assert exc.value.code == 0
    assert f"usage: slamperf {command}" in capsys.readouterr().out


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_registry_names_the_module_that_registers_the_command(command: str) -> None:
    parser = build_parser([command])
    sub = next(a for a in parser._actions if a.dest == "command")
    # The stage module replaced the empty help-only placeholder with its real parser.
    assert sub.choices[command].add_help
    assert len(sub.choices[command]._actions) > 1


def test_top_level_help_lists_all_commands_without_loading_stages() -> None:
    code = (
        "import sys, contextlib, io\n"
        "from slamperf.cli import main\n"
        "buf = io.StringIO()\n"
        "with contextlib.redirect_stdout(buf):\n"
        "    try:\n"
        "        main(['--help'])\n"
        "    except SystemExit:\n"
        "        pass\n"
        "print(buf.getvalue())\n"
        "print('LOADED', sorted(m for m in sys.modules if m in ('torch', 'mlflow', 'cv2')))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout
    for command in COMMANDS:
        assert command in out
    assert "LOADED []" in out


def test_known_error_is_one_line_and_exit_2(tmp_path, capsys) -> None:
    missing = tmp_path / "nope.txt"
    code = main(["label", "rpe", str(missing), str(missing), "--out", str(tmp_path / "o.csv")])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("slamperf label: error:")
    assert "nope.txt" in err[0]


def test_ctrl_c_is_one_line_exit_130_and_leaves_no_sequence(tmp_path) -> None:
    """SIGINT to a real long-running stage: exit 130, no traceback, no finished-looking output."""
    import signal
    import time

    out = tmp_path / "world"
    proc = subprocess.Popen(
        [sys.executable, "-m", "slamperf.cli", "synth", "--out", str(out), "--sequences", "1",
         "--frames", "3000", "--seed", "1", "--no-progress", "--workers", "1"],
        stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    deadline = time.monotonic() + 120
    # Interrupt once rendering has started (a temporary output exists), not during imports.
    while time.monotonic() < deadline and not any(out.parent.glob(".*")) and not out.exists():
        time.sleep(0.2)
    time.sleep(1.0)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=180)
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    assert err.strip().splitlines()[-1] == "slamperf synth: interrupted"
    assert not (out / "poses" / "00.txt").exists()


@pytest.mark.parametrize(
    ("old", "new"),
    [
        (["grid", "task", "m.csv", "--index", "3"], "slamperf train --manifest MANIFEST --index N"),
        (["grid", "images", "--runtime", "podman", "--out", "x.json"], "slamperf slam images"),
        (["grid", "summary", "--study", "s", "--uri", "u"], "slamperf mlflow summary"),
    ],
)
def test_moved_commands_refused_with_a_one_line_hint(old, new, capsys) -> None:
    assert main(old) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"slamperf grid: error: 'slamperf grid {old[1]}' moved: use '{new}'"]


@pytest.mark.parametrize(
    ("argv", "named"),
    [
        (["train", "--manifest", "m.csv", "--index", "0", "--out", "r"], "--out"),
        (["train", "--index", "0", "--out", "r"], "--index"),
        (["train", "--config", "c.yaml"], "--out"),
    ],
)
def test_train_modes_do_not_mix(argv, named, capsys) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and named in err[0]


def test_mlflow_summary_lists_the_figures(tmp_path, capsys) -> None:
    from slamperf.tracking.store import init_store
    from slamperf.tracking.views import runs_url

    figures = tmp_path / "figures"
    (figures / "sub").mkdir(parents=True)
    for name in ("fig3.png", "fig3.pdf", "sub/results.md", "notes.txt"):
        (figures / name).write_text("x")
    out = tmp_path / "summary.txt"
    uri = f"sqlite:///{tmp_path}/m.db"
    info = init_store(uri, "s1")  # a study whose grid has not finished a run yet
    argv = ["mlflow", "summary", "--study", "s1", "--tracking-uri", uri, "--figures", str(figures)]
    assert main([*argv, "--out", str(out)]) == 0
    lines = out.read_text().splitlines()
    assert capsys.readouterr().out == out.read_text()
    assert lines[0] == "study s1: done" and lines[1] == f"MLflow store: {uri}"
    assert f"--backend-store-uri {uri}" in lines[2]
    assert runs_url("http://127.0.0.1:5000", info.experiment_id) in lines[4]
    assert "val QWK" not in out.read_text()  # nothing to compare without runs
    at = lines.index(f"figures (3 files in {figures}):")
    assert lines[at + 1 :] == [
        f"  {figures / n}" for n in ("fig3.pdf", "fig3.png", "sub/results.md")
    ]


@pytest.mark.parametrize(
    "argv",
    [
        ["mlflow", "init", "--experiment", "s"],
        ["mlflow", "serve", "--artifacts", "a"],
        ["mlflow", "launch", "--experiment-id", "1", "--grid-file", "g.yaml"],
        ["mlflow", "summary", "--study", "s", "--figures", "f", "--out", "o"],
        ["figures", "--experiment", "s", "--out", "o"],
        ["grid", "submit", "m.csv", "--experiment", "s"],
        ["train", "--manifest", "m.csv", "--index", "0"],
        ["evaluate", "run", "--out", "o", "--experiment", "s"],
    ],
)
@pytest.mark.parametrize("old", ["--uri", "--backend-store-uri"])
def test_old_store_flags_refused_with_the_new_spelling(argv, old, capsys) -> None:
    """Every command that takes the MLflow store spells it --tracking-uri; the spellings
    used before exit 2 with one line naming it, before any work."""
    with pytest.raises(SystemExit) as done:
        main([*argv, old, "sqlite:////tmp/x.db"])
    assert done.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    prog = " ".join(["slamperf", *argv[: 2 if argv[0] in ("mlflow", "grid") else 1]])
    assert err == [f"{prog}: error: {old} is now --tracking-uri; use --tracking-uri"]
