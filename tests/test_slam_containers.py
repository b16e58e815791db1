"""Container runtimes for real: podman through the docker SDK, with stand-in and project images.

The stand-in images (docker/*-standin) obey the ORB-SLAM2 / LOAM entrypoint contract without
being those systems; they prove mounts, user, network isolation, logs, exit codes, timeouts,
clean-up and alignment. The project's own image (top-level Dockerfile) runs the real
orbslam3 and kiss-icp backends inside.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tarfile
import time
from pathlib import Path

import numpy as np
import pytest
from slam_scene import write_sequence

from slamperf import kitti
from slamperf.errors import SlamError
from slamperf.slam.backends.base import PROJECT_IMAGE as DEFAULT_IMAGE
from slamperf.slam.contract import FrameState, read_estimate
from slamperf.slam.run import run_slam
from slamperf.slam.runtimes import JobTimeout, Limits, Runtime, docker_client
from slamperf.slam.vocabulary import build_vocabulary, orb_descriptors

pytestmark = pytest.mark.containers

REPO = Path(__file__).resolve().parents[1]
BASE = os.environ.get("SLAMPERF_BASE_IMAGE", "localhost/slamperf-base:bookworm")
N = 15


@pytest.fixture(scope="module")
def client():
    return docker_client(Runtime.PODMAN)


@pytest.fixture(scope="module")
def standins(client) -> dict[str, str]:
    """Build both stand-in images from the base image (no network needed)."""
    tags = {}
    for name in ("orbslam2", "loam"):
        tag = f"localhost/slamperf-{name}-standin:test"
        client.images.build(
            path=str(REPO / "docker" / f"{name}-standin"),
            tag=tag,
            buildargs={"BASE": BASE},
            rm=True,
        )
        tags[name] = tag
    return tags


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_sequence(tmp_path_factory.mktemp("cscene"), N)


def leftover_containers(client, image: str) -> list:
    """SLAM containers of ``image`` still there (benchmarks may run the project image)."""
    return client.containers.list(all=True, filters={"label": "slamperf=slam", "ancestor": image})


def test_orbslam2_standin_plumbing_and_reset_alignment(client, standins, scene, tmp_path) -> None:
    out = tmp_path / "run"
    record = run_slam(
        "orbslam2", scene, out, runtime=Runtime.PODMAN, image=standins["orbslam2"],
        options={"env": {"STANDIN_DROP_FIRST": "4"}},
        limits=Limits(user="65534:65534", cpus=1.5, memory="256m"),
    )  # fmt: skip
    log = (out / "log.txt").read_text()
    assert "this is a stand-in, not ORB-SLAM2" in log
    assert f"n_frames={N} settings=KITTI00-02.yaml image_0={N} image_1={N} uid=65534" in log
    assert "sequence is read-only" in log
    assert "network interfaces: lo \n" in log  # network_mode none: loopback only
    assert (
        "limits cpu.max=150000 100000 memory.max=268435456" in log
        or "limits cpu.cfs_quota_us=150000 memory.limit_in_bytes=268435456" in log
    )
    est = read_estimate(out)
    np.testing.assert_array_equal(est.frames, np.arange(4, N))
    assert est.states[:5] == (FrameState.LOST,) * 4 + (FrameState.REINITIALISED,)
    np.testing.assert_allclose(est.poses[:, 2, 3], 0.5 * np.arange(N - 4))
    image = client.images.get(standins["orbslam2"])
    assert record["image"] == standins["orbslam2"]
    assert record["image_digest"] == image.attrs["RepoDigests"][0]
    assert record["image_digest"].startswith("localhost/slamperf-orbslam2-standin@sha256:")
    assert record["runtime"] == "podman" and record["exit_code"] == 0
    assert record["user"] == "65534:65534"
    assert record["limits"] == {
        "timeout_s": 3600.0,
        "cpus": 1.5,
        "memory": "256m",
        "user": "65534:65534",
    }
    assert json.loads((out / "run.json").read_text()) == record
    assert {"version", "settings", "seed", "wall_s", "frames_per_s", "host", "started"} <= set(
        record
    )
    assert record["settings"] == {"env": {"STANDIN_DROP_FIRST": "4"}} and record["frames"] == N
    assert all(p.stat().st_uid == os.getuid() for p in (out / "raw").iterdir())
    assert json.loads((out / "raw" / "job.json").read_text())["n_frames"] == N
    assert leftover_containers(client, standins["orbslam2"]) == []


def test_container_exit_code_is_an_error_with_log_tail(client, standins, scene, tmp_path) -> None:
    with pytest.raises(
        SlamError, match=r"exited with code 3; log tail:\n(.|\n)*exit code 3 as asked"
    ):
        run_slam(
            "orbslam2", scene, tmp_path / "run", runtime=Runtime.PODMAN, image=standins["orbslam2"],
            options={"env": {"STANDIN_EXIT_CODE": "3"}}, limits=Limits(user="0:0"),
        )  # fmt: skip
    assert not (tmp_path / "run").exists()
    # even root inside cannot write the image's file system, only /out
    log = (tmp_path / "run.failed-log.txt").read_text()
    assert "uid=0" in log and "root file system is read-only" in log
    assert "sequence is read-only" in log
    assert leftover_containers(client, standins["orbslam2"]) == []


def test_container_timeout_kills_and_removes_it(client, standins, scene, tmp_path) -> None:
    start = time.monotonic()
    with pytest.raises(JobTimeout, match=r"timeout of 3 s; log tail:\n(.|\n)*stand-in"):
        run_slam(
            "orbslam2", scene, tmp_path / "run", runtime=Runtime.PODMAN, image=standins["orbslam2"],
            options={"env": {"STANDIN_SLEEP_S": "120"}}, limits=Limits(timeout_s=3),
        )  # fmt: skip
    assert time.monotonic() - start < 60
    assert not (tmp_path / "run").exists()
    assert leftover_containers(client, standins["orbslam2"]) == []


def test_missing_image_and_container_only_backend(standins, scene, tmp_path) -> None:
    with pytest.raises(
        SlamError, match=r"image 'localhost/nope:1' not found \(build it with `make images`"
    ):
        run_slam(
            "orbslam2", scene, tmp_path / "run", runtime=Runtime.PODMAN, image="localhost/nope:1"
        )
    with pytest.raises(SlamError, match=r"orbslam2: --runtime apptainer needs --image FILE.sif"):
        run_slam("orbslam2", scene, tmp_path / "run", runtime=Runtime.APPTAINER)
    with pytest.raises(SlamError, match=r"orbslam2: runs only in a container"):
        run_slam("orbslam2", scene, tmp_path / "run")


def test_input_the_container_user_cannot_read_is_refused(standins, scene, tmp_path) -> None:
    seq = tmp_path / "sequences" / "00"
    shutil.copytree(scene, seq)
    (seq / "calib.txt").chmod(0o600)
    with pytest.raises(
        SlamError,
        match=r"podman: .*calib.txt has mode 0600; the container user 65534:65534 cannot read it",
    ):
        run_slam(
            "orbslam2", seq, tmp_path / "run", runtime=Runtime.PODMAN, image=standins["orbslam2"],
            limits=Limits(user="image"),
        )  # fmt: skip
    assert not (tmp_path / "run").exists()


def test_loam_standin_fewer_poses_aligned_by_timestamp(client, standins, scene, tmp_path) -> None:
    # runtime "docker": the same SDK on DOCKER_HOST (podman's docker-compatible socket here)
    run_slam("loam", scene, tmp_path / "run", runtime=Runtime.DOCKER, image=standins["loam"])
    est = read_estimate(tmp_path / "run")
    keep = np.flatnonzero(np.arange(N) % 3 != 2)
    np.testing.assert_array_equal(est.frames, keep)
    # 0.5 m per scan along velodyne x is 0.5 m along camera z through the scene's Tr
    np.testing.assert_allclose(est.poses[:, 2, 3], 0.5 * keep, atol=1e-9)
    np.testing.assert_allclose(est.poses[:, :2, 3], 0.0, atol=1e-9)
    assert est.states[2] is FrameState.LOST and est.states[3] is FrameState.REINITIALISED


@pytest.fixture(scope="module")
def project_image() -> str:
    """Build the top-level Dockerfile (pip needs PyPI: --network host and the host CA bundle)."""
    start = time.monotonic()
    cmd = [
        "podman", "build", "--network", "host", "-q",
        "-v", "/etc/ssl/certs/ca-certificates.crt:/run/host-ca.crt:ro",
        "--build-arg", f"BASE={BASE}", "-t", DEFAULT_IMAGE, str(REPO),
    ]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=1500)
    assert proc.returncode == 0, proc.stderr[-3000:]
    print(f"project image built in {time.monotonic() - start:.0f} s")
    return DEFAULT_IMAGE


def test_project_image_runs_orbslam3_and_kiss_icp(project_image, scene, tmp_path) -> None:
    images = [kitti.load_image(p) for p in kitti.list_frames(scene, "image_0")]
    voc = tmp_path / "voc.txt"
    build_vocabulary(orb_descriptors(images), voc)
    gt = kitti.read_poses(scene.parent.parent / "poses" / "00.txt")
    record = run_slam(
        "orbslam3",
        scene,
        tmp_path / "orb",
        runtime=Runtime.PODMAN,
        options={"vocabulary": str(voc)},
    )
    assert record["image"] == project_image and record["exit_code"] == 0
    assert record["version"].startswith("pyorbslam3")
    # "auto": a root caller runs the job as the image's non-root USER, anyone else as itself
    caller = f"{os.getuid()}:{os.getgid()}"
    assert record["user"] == ("1000:1000" if os.getuid() == 0 else caller)
    est = read_estimate(tmp_path / "orb")
    assert len(est.frames) >= N - 2
    rel_e = np.linalg.inv(est.poses[:-1]) @ est.poses[1:]
    rel_g = np.linalg.inv(gt[est.frames][:-1]) @ gt[est.frames][1:]
    err = np.linalg.norm(rel_e[:, :3, 3] - rel_g[:, :3, 3], axis=1)
    assert np.median(err) < 0.1, err
    # KISS-ICP is deterministic: the container must reproduce the native run, also as the
    # image's non-root USER (files come back to the caller)
    record = run_slam(
        "kiss-icp", scene, tmp_path / "kiss", runtime=Runtime.PODMAN, limits=Limits(user="image")
    )
    assert record["user"] == "1000:1000"
    assert all(p.stat().st_uid == os.getuid() for p in (tmp_path / "kiss" / "raw").iterdir())
    run_slam("kiss-icp", scene, tmp_path / "kiss-native")
    inside, native = read_estimate(tmp_path / "kiss"), read_estimate(tmp_path / "kiss-native")
    np.testing.assert_array_equal(inside.frames, np.arange(N))
    np.testing.assert_allclose(inside.poses, native.poses, atol=1e-6)


def test_sigint_to_slam_run_removes_the_container(client, standins, scene, tmp_path) -> None:
    """Ctrl-C of a real ``slamperf slam run``; while it runs, the engine shows the limits."""
    out = tmp_path / "run"
    cmd = [
        str(Path(sys.executable).parent / "slamperf"), "slam", "run", "--backend", "orbslam2",
        "--sequence", str(scene), "--out", str(out), "--runtime", "podman",
        "--image", standins["orbslam2"], "--cpus", "0.5", "--memory", "300m", "--user", "image",
        "--option", 'env={"STANDIN_SLEEP_S": "120"}',
    ]  # fmt: skip
    assert leftover_containers(client, standins["orbslam2"]) == []
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 90
        while not (running := leftover_containers(client, standins["orbslam2"])):
            assert proc.poll() is None, proc.stdout.read().decode()
            assert time.monotonic() < deadline, "no container appeared"
            time.sleep(0.2)
        attrs = client.api.inspect_container(running[0].id)
        host = attrs["HostConfig"]
        assert host["NanoCpus"] == 500_000_000 or (host["CpuQuota"], host["CpuPeriod"]) == (
            50_000,
            100_000,
        )
        assert host["Memory"] == 300 * 2**20
        assert host["NetworkMode"] == "none" and host["ReadonlyRootfs"] is True
        assert attrs["Config"]["User"] == "65534:65534"  # the image's non-root USER
        modes = {m["Destination"]: m["RW"] for m in attrs["Mounts"]}
        assert modes["/data/sequence"] is False and modes["/out"] is True
        assert [d for d, rw in modes.items() if rw] == ["/out"]
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=120)
    finally:
        if proc.poll() is None:  # a failed assertion above: still clean up through Ctrl-C
            proc.send_signal(signal.SIGINT)
            proc.wait(timeout=120)
    assert proc.returncode != 0
    assert leftover_containers(client, standins["orbslam2"]) == []
    assert not out.exists() and (tmp_path / "run.failed-log.txt").exists()


def test_oci_archive_for_apptainer(standins, tmp_path) -> None:
    """`podman save --format oci-archive`, the verifiable half of building a .sif offline."""
    archive = tmp_path / "standin.oci.tar"
    cmd = ["podman", "save", "--format", "oci-archive", "-o", str(archive), standins["loam"]]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    with tarfile.open(archive) as tar:
        names = set(tar.getnames())
        index = json.load(tar.extractfile("index.json"))
    assert {"oci-layout", "index.json"} <= names
    manifest = index["manifests"][0]
    assert manifest["mediaType"] == "application/vnd.oci.image.manifest.v1+json"
    assert f"blobs/sha256/{manifest['digest'].removeprefix('sha256:')}" in names
