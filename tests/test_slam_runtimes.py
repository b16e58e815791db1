"""Runtime pieces that need no container engine: the apptainer command line, container users.

Apptainer cannot be installed here (not in Debian 12's archive, not on PyPI), so its runtime is
checked as far as it can be without the binary: the exact argv it would run, and the errors
for a missing image and a missing executable.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from slam_scene import write_sequence

from slamperf.errors import SlamError
from slamperf.slam.backends.base import Job
from slamperf.slam.run import run_slam
from slamperf.slam.runtimes import (
    Limits,
    Mount,
    Runtime,
    apptainer_argv,
    container_user,
    unreadable_for,
)


def test_apptainer_argv_isolates_the_job(tmp_path: Path) -> None:
    seq, raw, voc = tmp_path / "seq", tmp_path / "raw", tmp_path / "voc.txt"
    mounts = [
        Mount(seq, "/data/sequence"),
        Mount(raw, "/out", read_only=False),
        Mount(voc, "/data/inputs/vocabulary.txt"),
    ]
    job = Job(("python", "-m", "slamperf.slam.worker", "kiss-icp"), {"OMP_NUM_THREADS": "2"})
    argv = apptainer_argv("/usr/bin/apptainer", "slamperf.sif", job, mounts, Limits(cpus=1.5))
    assert argv == [
        "/usr/bin/apptainer", "exec", "--containall", "--no-home", "--cleanenv",
        "--net", "--network", "none", "--cpus", "1.5", "--memory", "8g",
        "--bind", f"{seq}:/data/sequence:ro",
        "--bind", f"{raw}:/out:rw",
        "--bind", f"{voc}:/data/inputs/vocabulary.txt:ro",
        "--env", "OMP_NUM_THREADS=2",
        "slamperf.sif", "python", "-m", "slamperf.slam.worker", "kiss-icp",
    ]  # fmt: skip
    # the image's own entrypoint (container-only backends) is `run`; no limits when unset
    argv = apptainer_argv("apptainer", "docker-daemon://x:1", Job(()), mounts, Limits(0, 0, ""))
    assert argv[:2] == ["apptainer", "run"] and argv[-1] == "docker-daemon://x:1"
    assert "--cpus" not in argv and "--memory" not in argv


def test_apptainer_missing_image_and_missing_executable(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    seq = write_sequence(tmp_path / "scene", 3)
    with pytest.raises(SlamError, match=r"apptainer runtime: image 'nope.sif' not found"):
        run_slam("kiss-icp", seq, tmp_path / "run", runtime=Runtime.APPTAINER, image="nope.sif")
    sif = tmp_path / "slamperf.sif"
    sif.write_bytes(b"not really a SIF")
    monkeypatch.setenv("PATH", str(tmp_path / "empty-bin"))
    with pytest.raises(
        SlamError,
        match=r"apptainer runtime: no `apptainer` executable on PATH; install Apptainer "
        r"\(https://apptainer.org/docs/admin/main/installation.html(.|\n)*--runtime podman\|docker",
    ):
        run_slam("kiss-icp", seq, tmp_path / "run", runtime=Runtime.APPTAINER, image=str(sif))
    assert not (tmp_path / "run").exists()


def test_container_user(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(os, "getuid", lambda: 1234)
    monkeypatch.setattr(os, "getgid", lambda: 99)
    assert container_user(Limits(), "65534:65534") == "1234:99"  # the caller's own ids
    assert container_user(Limits(user="image"), "65534:65534") == "65534:65534"
    assert container_user(Limits(user="image"), "") == "0:0"  # an image without USER
    assert container_user(Limits(user="7:8"), "65534:65534") == "7:8"
    monkeypatch.setattr(os, "getuid", lambda: 0)
    monkeypatch.setattr(os, "getgid", lambda: 0)
    assert container_user(Limits(), "65534:65534") == "65534:65534"  # root: the image's USER
    assert container_user(Limits(), "") == "0:0"  # an image without USER: root as the caller
    assert container_user(Limits(), "root") == "0:0"


def test_unreadable_inputs_are_found_before_the_container_starts(tmp_path: Path) -> None:
    seq = tmp_path / "seq"
    (seq / "image_0").mkdir(parents=True)
    png, voc = seq / "image_0" / "000000.png", tmp_path / "voc.txt"
    png.write_bytes(b"x")
    voc.write_bytes(b"x")
    for path, mode in ((seq, 0o755), (seq / "image_0", 0o755), (png, 0o644), (voc, 0o644)):
        path.chmod(mode)
    os.chown(voc, 0, 0)
    mounts = [
        Mount(seq, "/data/sequence"),
        Mount(voc, "/data/inputs/v"),
        Mount(tmp_path, "/out", False),
    ]
    assert unreadable_for("1000:1000", mounts) is None
    voc.chmod(0o600)  # as slamperf's atomic writes leave it
    assert unreadable_for("1000:1000", mounts) == (voc, 0o600)
    assert unreadable_for("0:0", mounts) is None and unreadable_for("slamperf", mounts) is None
    os.chown(voc, 1000, 1000)
    assert unreadable_for("1000:1000", mounts) is None  # its owner may
    (seq / "image_0").chmod(0o700)
    assert unreadable_for("1000:1000", mounts) == (seq / "image_0", 0o700)
    os.chown(seq / "image_0", 0, 1000)
    (seq / "image_0").chmod(0o750)
    assert unreadable_for("1000:1000", mounts) is None  # through its group
