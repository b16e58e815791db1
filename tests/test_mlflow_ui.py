"""The MLflow UI, in a real headless Chromium: a grid's runs, and the summary's links.

``mlflow ui`` serves a React app: the page is only filled after its scripts fetch the runs,
so the test polls the page's visible text (:class:`_Chromium`) until it shows what it waits
for, within a deadline. The runs table nests children under their (collapsed) parent, so the
experiment page shows the parent and the count of matching runs, and a child's own page
shows its parent link. The study summary's two direct links
(:func:`slamperf.tracking.summary.study_summary`) open MLflow's comparison of the grid's runs
and the runs table on the saved headline-metrics view, each with the runs and a metric. The
UI is started through ``slamperf mlflow serve --ui``, bound to 127.0.0.1. The screenshots
stay in the test's tmp_path (pytest keeps the last three runs' folders), and are also copied
into ``$SLAMPERF_TEST_ARTIFACTS/mlflow_ui/`` when that is set: a test never writes the
checkout's results/, which belongs to the user's runs.
"""

from __future__ import annotations

import base64
import contextlib
import json
import os
import re
import select
import shutil
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest
from test_tracking_support import migrated_template, simulate_training, store_copy

from slamperf.tracking.observer import MlflowObserver
from slamperf.tracking.runs import PARENT_TAG, start_launch_run
from slamperf.tracking.serve import free_port, wait_healthy
from slamperf.tracking.store import init_store
from slamperf.tracking.summary import study_summary

ARTIFACTS = os.environ.get("SLAMPERF_TEST_ARTIFACTS")
CHROMIUM = "/usr/bin/chromium"


class _Chromium:
    """Headless Chromium driven over the DevTools protocol on a pipe (no websocket, no driver).

    ``--remote-debugging-pipe``: Chromium reads JSON commands, each ended by a NUL byte, from
    fd 3 and writes replies and events to fd 4. A page is opened and its visible text polled
    until it shows what the test waits for, within a deadline: the UI's scripts fetch the runs
    after load, as slowly as a loaded machine makes them. (``--dump-dom`` with a virtual-time
    budget was used before; virtual time does not advance while a fetch is pending, so under
    load the dump never came and the call ran into its 240 s timeout.) Flags: those of the
    machine notes (/work/.library/env/machines/python.md) for Chromium on a closed network.
    """

    FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
             "--disable-background-networking", "--disable-component-update", "--disable-sync",
             "--window-size=1400,900")  # fmt: skip

    def __init__(self, profile: Path) -> None:
        to_chromium, self._commands = os.pipe()
        self._replies, from_chromium = os.pipe()
        cmd = ["bash", "-c", f'exec "$0" "$@" 3<&{to_chromium} 4>&{from_chromium}', CHROMIUM,
               *self.FLAGS, f"--user-data-dir={profile}", "--remote-debugging-pipe",
               "about:blank"]  # fmt: skip
        self.proc = subprocess.Popen(
            cmd, pass_fds=(to_chromium, from_chromium), stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL, start_new_session=True,
        )  # fmt: skip
        os.close(to_chromium)
        os.close(from_chromium)
        self._buffer, self._id = b"", 0

    def call(self, method: str, timeout: float = 120, **params) -> dict:
        """One command; its result (events in between are dropped)."""
        session = params.pop("session", None)
        self._id += 1
        message = {"id": self._id, "method": method, "params": params}
        if session:
            message["sessionId"] = session
        os.write(self._commands, json.dumps(message).encode() + b"\0")
        deadline = time.monotonic() + timeout
        while True:
            while b"\0" in self._buffer:
                raw, self._buffer = self._buffer.split(b"\0", 1)
                reply = json.loads(raw)
                if reply.get("id") == self._id:
                    assert "error" not in reply, reply
                    return reply["result"]
            left = deadline - time.monotonic()
            assert left > 0 and select.select([self._replies], [], [], left)[0], (
                f"Chromium did not answer {method} within {timeout:.0f} s"
            )
            chunk = os.read(self._replies, 1 << 20)
            assert chunk, f"Chromium exited (code {self.proc.poll()}) during {method}"
            self._buffer += chunk

    def page_text(self, url: str, wanted: list[str], screenshot: Path, timeout: float = 180) -> str:
        """Open ``url``; its visible text once every string of ``wanted`` shows (polled)."""
        target = self.call("Target.createTarget", url=url)["targetId"]
        session = self.call("Target.attachToTarget", targetId=target, flatten=True)["sessionId"]
        deadline, text = time.monotonic() + timeout, ""
        while time.monotonic() < deadline:
            value = self.call(
                "Runtime.evaluate", session=session, returnByValue=True,
                expression="document.body ? document.body.innerText : ''",
            )["result"].get("value")  # fmt: skip
            text = " ".join(str(value or "").split())
            if all(w in text for w in wanted):
                break
            time.sleep(0.5)
        shot = self.call("Page.captureScreenshot", session=session)["data"]
        screenshot.write_bytes(base64.b64decode(shot))
        self.call("Target.closeTarget", targetId=target)
        missing = [w for w in wanted if w not in text]
        assert not missing, (
            f"{url}: {missing} not shown within {timeout:.0f} s; page: {text[:3000]}"
        )
        return text

    def close(self) -> None:
        with contextlib.suppress(OSError, AssertionError):
            self.call("Browser.close", timeout=20)
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait(timeout=60)
        os.close(self._commands)
        os.close(self._replies)


@contextlib.contextmanager
def _chromium(profile: Path):
    browser = _Chromium(profile)
    try:
        yield browser
    finally:
        browser.close()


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

        summary = study_summary(uri, "ui-study", tmp_path / "figures", parent, ui=url)
        links = dict(re.findall(r"^  (the .*?): (http\S+)$", summary, flags=re.M))
        assert sorted(links) == [
            "the 2 runs side by side",
            "the grid's runs with the headline metrics",
        ]
        with _chromium(tmp_path / "profile") as browser:
            browser.page_text(
                f"{url}/#/experiments/{info.experiment_id}/runs",
                ["ui-study", "grid-launch", "3 matching runs"],
                tmp_path / "experiment.png",
            )
            child = browser.page_text(
                f"{url}/#/experiments/{info.experiment_id}/runs/{children['config-1']}",
                ["config-1", "Parent run", "grid-launch"],  # the parent's name comes last
                tmp_path / "child.png",
            )
            at = child.find("Parent run")
            assert re.search(r"Parent run\s+grid-launch", child), child[at - 200 : at + 300]
            # the summary's direct links: the comparison of the grid's runs with their metrics,
            # and the runs table on the saved view, a headline metric as a column
            # (the comparison lists metrics as rows, alphabetically, as many as the window
            # holds: train.loss is among the first, after the baselines)
            compare = browser.page_text(
                links["the 2 runs side by side"],
                ["Comparing 2 Runs", "config-0", "config-1", "train.loss"],
                tmp_path / "compare.png",
            )
            assert re.search(r"Run Name:\s+config-0\s+config-1", compare)
            view = browser.page_text(
                links["the grid's runs with the headline metrics"],
                # val.r.kappa: a column header (val.t.kappa also names the sort order)
                ["config-0", "config-1", "Metrics", "val.r.kappa"],
                tmp_path / "view.png",
            )
            assert "grid-launch" not in view  # the view lists the configurations only
    for shot in ("experiment.png", "child.png", "compare.png", "view.png"):
        assert (tmp_path / shot).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        if ARTIFACTS:
            (Path(ARTIFACTS) / "mlflow_ui").mkdir(parents=True, exist_ok=True)
            shutil.copyfile(tmp_path / shot, Path(ARTIFACTS) / "mlflow_ui" / shot)
