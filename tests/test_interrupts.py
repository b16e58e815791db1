"""Ctrl-C as a terminal sends it (SIGINT to the whole process group) at the awkward moments:
while the command imports its stage, while synth starts its render workers, and while they run.

Each case waits for the moment itself (a library mapped into the process, worker processes
present) instead of a fixed delay, so a loaded machine moves the moment, not the outcome.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest


def _maps(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/maps").read_text()
    except OSError:
        return ""


def _children(pid: int) -> list[int]:
    try:
        text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    except OSError:
        return []
    return [int(c) for c in text.split()]


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


def _interrupt_when(argv: list[str], moment: Callable[[int], bool]) -> tuple[int, str]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "slamperf.cli", *argv],
        stderr=subprocess.PIPE, text=True, start_new_session=True,
    )  # fmt: skip
    deadline = time.monotonic() + 240
    try:
        while not moment(proc.pid):
            assert proc.poll() is None, "the command ended before the moment came"
            assert time.monotonic() < deadline, "the moment never came"
            time.sleep(0.005)
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=120)
        for _ in range(100):  # workers get SIGTERM from the pool as the parent leaves it
            if not _group_alive(proc.pid):
                break
            time.sleep(0.1)
        assert not _group_alive(proc.pid), "a process of the command outlived it"
    finally:
        if _group_alive(proc.pid):
            os.killpg(proc.pid, signal.SIGKILL)
    return proc.returncode, err


def _assert_one_line(code: int, err: str, command: str) -> None:
    assert code == 130, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    lines = [line for line in err.splitlines() if " INFO " not in line]  # library log lines
    assert lines == [f"slamperf {command}: interrupted"], err


def _synth(tmp_path: Path, workers: int) -> list[str]:
    return ["synth", "--out", str(tmp_path / "w"), "--sequences", "1", "--frames", "400",
            "--no-progress", "--workers", str(workers)]  # fmt: skip


def test_while_the_stage_module_imports(tmp_path: Path) -> None:
    """Stage imports take 1-3 s (OpenCV, numpy); SIGINT once numpy is being loaded."""
    code, err = _interrupt_when(_synth(tmp_path, 1), lambda pid: "numpy" in _maps(pid))
    _assert_one_line(code, err, "synth")


def test_while_training_imports_torch(tmp_path: Path) -> None:
    argv = ["train", "--out", str(tmp_path / "run"), "--table", str(tmp_path / "t.csv")]
    code, err = _interrupt_when(argv, lambda pid: "libtorch" in _maps(pid))
    _assert_one_line(code, err, "train")


@pytest.mark.parametrize("when", ["workers starting", "workers rendering"])
def test_synth_workers_print_nothing(tmp_path: Path, when: str) -> None:
    seq = tmp_path / "w" / "sequences"
    moments = {
        "workers starting": lambda pid: len(_children(pid)) >= 3,  # resource tracker + 2
        "workers rendering": lambda pid: any(seq.glob(".00.*.tmp/image_0/*.png")),
    }
    code, err = _interrupt_when(_synth(tmp_path, 2), moments[when])
    _assert_one_line(code, err, "synth")
    assert not (tmp_path / "w" / "poses" / "00.txt").exists()
    assert (list(seq.glob(".00.*.tmp")) if seq.exists() else []) == []  # atomic_dir cleaned up


def test_sigint_stops_a_command_started_with_sigint_ignored(tmp_path: Path) -> None:
    """What a background job of a non-interactive shell inherits (``make test &``): SIGINT
    ignored. The SIGINT-to-child tests hung there (the child ran on); reproduced with
    ``bash -c 'pytest tests/test_cli.py -k ctrl_c & wait'``, whatever the dependency pins."""
    out = tmp_path / "w"

    def ignore_sigint() -> None:
        signal.signal(signal.SIGINT, signal.SIG_IGN)

    proc = subprocess.Popen(
        [sys.executable, "-m", "slamperf.cli", *_synth(tmp_path, 1)],
        stderr=subprocess.PIPE, text=True, preexec_fn=ignore_sigint,
    )  # fmt: skip
    deadline = time.monotonic() + 240
    while not any(out.glob("sequences/.00.*.tmp/image_0/*.png")):
        assert proc.poll() is None and time.monotonic() < deadline, proc.stderr
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    _assert_one_line(proc.returncode, err, "synth")
