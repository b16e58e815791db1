"""The MLflow UI, in a real headless Chromium, lists a grid's parent and child runs.

``mlflow ui`` serves a React app: the page is only filled after its scripts fetch the runs,
so Chromium runs with a virtual-time budget before dumping the DOM. The runs table nests
children under their (collapsed) parent, so the experiment page shows the parent and the
count of matching runs, and a child's own page shows its parent link. The UI is started
through ``slamperf mlflow serve --ui``, bound to 127.0.0.1. The screenshots stay in the test's
tmp_path (pytest keeps the last three runs' folders), and are also copied into
``$SLAMPERF_TEST_ARTIFACTS/mlflow_ui/`` when that is set: a test never writes the checkout's
results/, which belongs to the user's runs.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import urllib.request
from pathlib import Path

import pytest
from test_tracking_support import migrated_template, simulate_training, store_copy

from slamperf.tracking.observer import MlflowObserver
from slamperf.tracking.runs import PARENT_TAG, start_launch_run
from slamperf.tracking.serve import free_port, wait_healthy
from slamperf.tracking.store import init_store

ARTIFACTS = os.environ.get("SLAMPERF_TEST_ARTIFACTS")
CHROMIUM = "/usr/bin/chromium"


def _page(url: str, profile: Path, screenshot: Path) -> str:
    """The DOM of ``url`` after its scripts ran; also a screenshot of it."""
    done = subprocess.run(
        [
            CHROMIUM,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--no-first-run",
            f"--user-data-dir={profile}",
            "--window-size=1400,900",
            "--virtual-time-budget=20000",
            f"--screenshot={screenshot}",
            "--dump-dom",
            url,
        ],
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    text = re.sub(r"<script.*?</script>|<style.*?</style>", " ", done.stdout, flags=re.S)
    return " ".join(re.sub(r"<[^>]+>", " ", text).split())


def _search(url: str, experiment_id: str) -> list[dict]:
    """The runs as the page fetches them (``/ajax-api/2.0/mlflow/runs/search``)."""
    body = json.dumps({"experiment_ids": [experiment_id], "max_results": 100}).encode()
    request = urllib.request.Request(
        f"{url}/ajax-api/2.0/mlflow/runs/search", body, {"Content-Type": "application/json"}
    )
    with urllib.request.urlopen(request, timeout=30) as reply:
        return json.loads(reply.read())["runs"]


@contextlib.contextmanager
def _cli_ui(uri: str, artifacts: Path):
    """``slamperf mlflow serve --ui`` in the background; its URL once it answers."""
    port = free_port()
    cmd = [
        sys.executable,
        "-m",
        "slamperf",
        "mlflow",
        "serve",
        "--ui",
        "--tracking-uri",
        uri,
        "--artifacts",
        str(artifacts),
        "--port",
        str(port),
    ]
    proc = subprocess.Popen(
        cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    url = f"http://127.0.0.1:{port}"
    try:
        wait_healthy(url, 180, proc)
        yield url
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=30)


@pytest.mark.slow
@pytest.mark.browser
def test_ui_lists_parent_and_child_runs(tmp_path, tmp_path_factory):
    uri = store_copy(migrated_template(tmp_path_factory), tmp_path / "mlflow.db")
    info = init_store(uri, "ui-study")
    parent = start_launch_run(uri, info.experiment_id, {"grid": "ui"}, name="grid-launch").run_id
    children = {}
    for i in range(2):
        observer = MlflowObserver(
            uri, info.experiment_id, parent, log_model=False, run_name=f"config-{i}"
        )
        children[f"config-{i}"] = simulate_training(observer, {"i": i}, tmp_path, seed=i).run_id

    with _cli_ui(uri, tmp_path / "artifacts") as url:
        runs = _search(url, info.experiment_id)
        tags = {
            r["info"]["run_name"]: {t["key"]: t["value"] for t in r["data"]["tags"]} for r in runs
        }
        assert sorted(tags) == ["config-0", "config-1", "grid-launch"]
        assert all(tags[name][PARENT_TAG] == parent for name in children)

        experiment = _page(
            f"{url}/#/experiments/{info.experiment_id}/runs",
            tmp_path / "p",
            tmp_path / "experiment.png",
        )
        assert "ui-study" in experiment
        assert "grid-launch" in experiment
        assert "3 matching runs" in experiment

        child = _page(
            f"{url}/#/experiments/{info.experiment_id}/runs/{children['config-1']}",
            tmp_path / "p",
            tmp_path / "child.png",
        )
        assert "config-1" in child
        assert re.search(r"Parent run\s+grid-launch", child)
    for shot in ("experiment.png", "child.png"):
        assert (tmp_path / shot).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        if ARTIFACTS:
            (Path(ARTIFACTS) / "mlflow_ui").mkdir(parents=True, exist_ok=True)
            shutil.copyfile(tmp_path / shot, Path(ARTIFACTS) / "mlflow_ui" / shot)
