"""Container runtimes for real: podman through the docker SDK, with the project's images.

The test probe (tests/containers/probe, a few lines of bash on the base image, not a SLAM
system) is run through the runtime layer itself (:func:`run_docker`) and reports from inside
what a job sees: user, read-only mounts and root, network interfaces, cgroup limits. The
project's own image (top-level Dockerfile, built by ``docker/build.sh project``) runs the real
orbslam3 and kiss-icp backends through ``run_slam``: exit codes, timeouts, Ctrl-C and clean-up
are checked on those real runs. ORB-SLAM2 and A-LOAM run in their own images in
tests/test_slam_orbslam2.py and tests/test_slam_loam.py.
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
from slam_images import build_image
from slam_scene import write_sequence

from slamperf import kitti
from slamperf.errors import SlamError
from slamperf.slam.backends.base import PROJECT_IMAGE, Job
from slamperf.slam.contract import read_estimate
from slamperf.slam.run import run_slam
from slamperf.slam.runtimes import JobTimeout, Limits, Mount, Runtime, docker_client, run_docker
from slamperf.slam.vocabulary import build_vocabulary, orb_descriptors

pytestmark = pytest.mark.containers

REPO = Path(__file__).resolve().parents[1]
BASE = os.environ.get("SLAMPERF_BASE_IMAGE", "localhost/slamperf-base:bookworm")
PROBE = "localhost/slamperf-test-probe:test"
N = 15


@pytest.fixture(scope="module")
def client():
    return docker_client(Runtime.PODMAN)


@pytest.fixture(scope="module")
def probe(client) -> str:
    """Build the test probe from the base image (no network needed)."""
    client.images.build(
        path=str(REPO / "tests" / "containers" / "probe"), tag=PROBE, buildargs={"BASE": BASE}
    )
    return PROBE


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_sequence(tmp_path_factory.mktemp("cscene"), N)


def leftover_containers(client, image: str) -> list:
    """SLAM containers of ``image`` still there (benchmarks may run the project image)."""
    return client.containers.list(all=True, filters={"label": "slamperf=slam", "ancestor": image})


def _probe_run(probe: str, scene: Path, out: Path, limits: Limits, **env: str):
    out.mkdir()
    mounts = [Mount(scene, "/data/sequence"), Mount(out, "/out", read_only=False)]
    return run_docker(Runtime.PODMAN, probe, Job((), env), mounts, out.parent / "log.txt", limits)


def test_what_a_job_sees_inside_the_container(client, probe, scene, tmp_path) -> None:
    outcome = _probe_run(
        probe, scene, tmp_path / "out", Limits(user="65534:65534", cpus=1.5, memory="256m")
    )
    log = (tmp_path / "log.txt").read_text()
    assert outcome.exit_code == 0, log
    files = sum(1 for p in scene.rglob("*") if p.is_file())
    assert "probe: uid=65534 gid=65534" in log
    assert f"probe: sequence files: {files}" in log
    assert "probe: sequence read-only" in log and "probe: root read-only" in log
    assert "probe: tmp writable" in log
    assert "probe: interfaces: lo \n" in log  # network_mode none: loopback only
    assert (
        "limits cpu.max=150000 100000 memory.max=268435456" in log
        or "limits cpu.cfs_quota_us=150000 memory.limit_in_bytes=268435456" in log
    )
    # /out was the one writable mount; what the job wrote there comes back to the caller
    assert (tmp_path / "out" / "probe.txt").read_text() == "seen by the probe\n"
    assert (tmp_path / "out" / "probe.txt").stat().st_uid == os.getuid()
    image = client.images.get(probe)
    assert outcome.image_digest == image.attrs["RepoDigests"][0]
    assert outcome.user == "65534:65534"
    # "image": the image's own non-root USER; even root inside sees a read-only root
    outcome = _probe_run(probe, scene, tmp_path / "root", Limits(user="0:0"), PROBE_EXIT_CODE="3")
    assert outcome.exit_code == 3
    log = (tmp_path / "log.txt").read_text()
    assert "probe: uid=0" in log and log.count("probe: root read-only") == 2
    assert "exiting with code 3 as asked" in log
    assert leftover_containers(client, probe) == []


def test_container_timeout_kills_and_removes_it(client, probe, scene, tmp_path) -> None:
    start = time.monotonic()
    with pytest.raises(JobTimeout, match=r"timeout of 3 s; log tail:\n(.|\n)*probe: uid="):
        _probe_run(probe, scene, tmp_path / "out", Limits(timeout_s=3), PROBE_SLEEP_S="120")
    assert time.monotonic() - start < 60
    assert leftover_containers(client, probe) == []


def test_missing_image_and_container_only_backend(scene, tmp_path) -> None:
    voc = tmp_path / "voc.txt"
    build_vocabulary(orb_descriptors([kitti.load_image(scene / "image_0" / "000000.png")]), voc)
    with pytest.raises(
        SlamError, match=r"image 'localhost/nope:1' not found \(build it with `make images`"
    ):
        run_slam(
            "orbslam2", scene, tmp_path / "run", runtime=Runtime.PODMAN, image="localhost/nope:1",
            options={"vocabulary": str(voc)},
        )  # fmt: skip
    with pytest.raises(SlamError, match=r"orbslam2: --runtime apptainer needs --image FILE.sif"):
        run_slam("orbslam2", scene, tmp_path / "run", runtime=Runtime.APPTAINER)
    with pytest.raises(SlamError, match=r"orbslam2: runs only in a container"):
        run_slam("orbslam2", scene, tmp_path / "run")
    assert not (tmp_path / "run").exists()


@pytest.fixture(scope="module")
def project_image() -> str:
    """The top-level Dockerfile's image, as `make images` builds it (skipped when up to date)."""
    build_image("project")
    return PROJECT_IMAGE


@pytest.fixture(scope="module")
def vocabulary(scene: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    images = [kitti.load_image(p) for p in kitti.list_frames(scene, "image_0")]
    voc = tmp_path_factory.mktemp("voc") / "voc.txt"
    build_vocabulary(orb_descriptors(images), voc)
    voc.chmod(0o644)  # the image's non-root user reads it
    return voc


def test_project_image_runs_orbslam3_and_kiss_icp(
    project_image, vocabulary, scene, tmp_path
) -> None:
    gt = kitti.read_poses(scene.parent.parent / "poses" / "00.txt")
    record = run_slam(
        "orbslam3",
        scene,
        tmp_path / "orb",
        runtime=Runtime.PODMAN,
        options={"vocabulary": str(vocabulary)},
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


def test_input_the_container_user_cannot_read_is_refused(project_image, scene, tmp_path) -> None:
    seq = tmp_path / "sequences" / "00"
    shutil.copytree(scene, seq)
    (seq / "calib.txt").chmod(0o600)
    with pytest.raises(
        SlamError,
        match=r"podman: .*calib.txt has mode 0600; the container user 1000:1000 cannot read it",
    ):
        run_slam(
            "kiss-icp", seq, tmp_path / "run", runtime=Runtime.PODMAN, limits=Limits(user="image")
        )
    assert not (tmp_path / "run").exists()


def test_sigint_to_slam_run_removes_the_container(
    client, project_image, vocabulary, scene, tmp_path
) -> None:
    """Ctrl-C of a real ``slamperf slam run`` (ORB-SLAM3 paced to its timestamps, 2 s apart,
    so it runs for ~30 s); while it runs, the engine shows the limits."""
    seq = tmp_path / "sequences" / "00"
    shutil.copytree(scene, seq)
    kitti.write_times(seq / "times.txt", 2.0 * np.arange(N))
    out = tmp_path / "run"
    cmd = [
        str(Path(sys.executable).parent / "slamperf"), "slam", "run", "--backend", "orbslam3",
        "--sequence", str(seq), "--out", str(out), "--runtime", "podman",
        "--vocabulary", str(vocabulary), "--cpus", "0.5", "--memory", "1g", "--user", "image",
    ]  # fmt: skip
    assert leftover_containers(client, project_image) == []
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 90
        while not (running := leftover_containers(client, project_image)):
            assert proc.poll() is None, proc.stdout.read().decode()
            assert time.monotonic() < deadline, "no container appeared"
            time.sleep(0.2)
        attrs = client.api.inspect_container(running[0].id)
        host = attrs["HostConfig"]
        assert host["NanoCpus"] == 500_000_000 or (host["CpuQuota"], host["CpuPeriod"]) == (
            50_000,
            100_000,
        )
        assert host["Memory"] == 2**30
        assert host["NetworkMode"] == "none" and host["ReadonlyRootfs"] is True
        assert attrs["Config"]["User"] == "1000:1000"  # the image's non-root USER
        modes = {m["Destination"]: m["RW"] for m in attrs["Mounts"]}
        assert modes["/data/sequence"] is False and modes["/out"] is True
        assert [d for d, rw in modes.items() if rw] == ["/out"]
        time.sleep(2.0)  # inside the job's frame loop, not its start-up
        proc.send_signal(signal.SIGINT)
        out_text = proc.communicate(timeout=120)[0].decode()
    finally:
        if proc.poll() is None:  # a failed assertion above: still clean up through Ctrl-C
            proc.send_signal(signal.SIGINT)
            proc.wait(timeout=120)
    assert proc.returncode == 130, out_text
    assert "Traceback" not in out_text
    assert out_text.strip().splitlines()[-1] == "slamperf slam: interrupted"
    assert leftover_containers(client, project_image) == []
    assert not out.exists() and (tmp_path / "run.failed-log.txt").exists()


def test_oci_archive_for_apptainer(probe, tmp_path) -> None:
    """`podman save --format oci-archive`, the verifiable half of building a .sif offline."""
    archive = tmp_path / "probe.oci.tar"
    cmd = ["podman", "save", "--format", "oci-archive", "-o", str(archive), probe]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    with tarfile.open(archive) as tar:
        names = set(tar.getnames())
        index = json.load(tar.extractfile("index.json"))
    assert {"oci-layout", "index.json"} <= names
    manifest = index["manifests"][0]
    assert manifest["mediaType"] == "application/vnd.oci.image.manifest.v1+json"
    assert f"blobs/sha256/{manifest['digest'].removeprefix('sha256:')}" in names
