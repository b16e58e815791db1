"""Faults a long run meets: the process SIGKILLed mid-epoch (no handler runs).

What must survive: the last checkpoint; what is lost: the epoch in progress only, redone on
``--resume`` with no epoch recorded twice.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import yaml
from train_tables import make_table, tiny_config

from slamperf.cli import main


def test_sigkill_mid_epoch_resumes_from_the_last_checkpoint(tmp_path: Path) -> None:
    table = make_table(tmp_path / "data", {"train": 32, "val": 8})
    config = tmp_path / "train.yaml"
    config.write_text(yaml.safe_dump({"train": tiny_config(table, epochs=4)}))
    run = tmp_path / "run"
    history = run / "history.jsonl"
    proc = subprocess.Popen(
        [sys.executable, "-m", "slamperf.cli", "train", "--config", str(config), "--out", str(run)],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True,
    )  # fmt: skip
    deadline = time.monotonic() + 300
    while not (history.exists() and history.read_text().count("\n") >= 1):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "the first epoch did not finish in time"
        time.sleep(0.02)
    time.sleep(0.3)  # into the next epoch
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    done_before = [json.loads(line)["epoch"] for line in history.read_text().splitlines()]
    assert done_before and not (run / "result.json").exists()
    assert (run / "checkpoint.pt").is_file()
    assert main(["train", "--config", str(config), "--out", str(run), "--resume"]) == 0
    epochs = [json.loads(line)["epoch"] for line in history.read_text().splitlines()]
    assert epochs == [0, 1, 2, 3]  # each once: the killed epoch redone, none duplicated
    assert json.loads((run / "result.json").read_text())
