"""Feed a KITTI-layout sequence to A-LOAM scan by scan and record its mapped odometry.

Runs inside the docker/loam image (Debian's python3 and rospy; no slamperf there). It starts
A-LOAM's three nodes with roslaunch (which starts the master: no network, everything on
127.0.0.1), waits until every link of the node graph is connected, then in lock step: publish
``velodyne/NNNNNN.bin`` on ``/velodyne_points`` stamped with its ``times.txt`` entry, wait for
the ``/aft_mapped_to_init`` message with that stamp, record it, and only then publish the next
scan. A-LOAM drops scans when they arrive faster than mapping runs; in lock step nothing queues,
so every scan gets a pose and the result does not depend on the machine's speed.

Output in OUT (written under temporary names, renamed when complete):
- ``odometry.tum``: one row per scan, ``stamp tx ty tz qx qy qz qw``: the mapped pose of the
  scan's velodyne frame in A-LOAM's world frame (``/camera_init``, the first scan's velodyne
  frame; slamperf.slam.backends.loam turns it into camera-0 poses);
- ``timing.json``: ``{"frames", "seconds"}`` of the lock-step loop (start-up excluded).

A scan whose pose does not come within ``scan_timeout_s`` seconds (``job.json``; default 60), or a node that dies, ends the
run with exit code 1 and a line that says which scan and why; the nodes' output is in the log.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import rosgraph
import rospy
from nav_msgs.msg import Odometry
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header

LAUNCH = "/opt/slamperf/aloam.launch"
#: Seconds added to times.txt stamps when publishing: ROS reads a zero stamp as "unset".
OFFSET = 1000.0
#: A mapped pose belongs to a scan when its stamp is this close (ROS stamps are integer ns).
STAMP_TOL = 1e-6
#: Publisher → subscriber links of A-LOAM's graph that must be up before the first scan
#: (a message published before its subscriber connected is lost, and scan 0 with it).
LINKS = (
    "/velodyne_points",
    "/velodyne_cloud_2",
    "/laser_cloud_sharp",
    "/laser_cloud_less_sharp",
    "/laser_cloud_flat",
    "/laser_cloud_less_flat",
    "/laser_cloud_corner_last",
    "/laser_cloud_surf_last",
    "/velodyne_cloud_3",
    "/laser_odom_to_init",
    "/aft_mapped_to_init",
)
FIELDS = [
    PointField(name, 4 * i, PointField.FLOAT32, 1)
    for i, name in enumerate(("x", "y", "z", "intensity"))
]


class BridgeError(Exception):
    """The run cannot go on; the message says which scan and why."""


class Mapped:
    """The latest ``/aft_mapped_to_init`` message, handed from rospy's thread to the loop."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.msgs: list[Odometry] = []

    def callback(self, msg: Odometry) -> None:
        with self.cond:
            self.msgs.append(msg)
            self.cond.notify_all()

    def wait_for(self, stamp: float, timeout: float, alive) -> Odometry:
        """The message stamped ``stamp``; BridgeError on timeout or when ``alive()`` fails."""
        deadline = time.monotonic() + timeout
        with self.cond:
            while True:
                for i, msg in enumerate(self.msgs):
                    got = msg.header.stamp.to_sec()
                    if abs(got - stamp) <= STAMP_TOL:
                        del self.msgs[: i + 1]
                        return msg
                    if got > stamp + STAMP_TOL:
                        raise BridgeError(
                            f"mapped pose stamped {got - OFFSET:.6f} s while waiting for "
                            f"{stamp - OFFSET:.6f} s (A-LOAM skipped a scan)"
                        )
                left = deadline - time.monotonic()
                if left <= 0:
                    raise BridgeError(f"no mapped pose within {timeout:g} s")
                alive()
                self.cond.wait(min(left, 0.5))


def cloud(points: np.ndarray, stamp: float) -> PointCloud2:
    """(N, 4) float32 x y z reflectance → PointCloud2 (bytes as stored, no per-point Python)."""
    header = Header(stamp=rospy.Time.from_sec(stamp), frame_id="velodyne")
    return PointCloud2(
        header=header,
        height=1,
        width=len(points),
        fields=FIELDS,
        is_bigendian=False,
        point_step=16,
        row_step=16 * len(points),
        data=points.astype("<f4").tobytes(),
        is_dense=True,
    )


def wait_graph(launch: subprocess.Popen, pub: rospy.Publisher, sub, timeout: float) -> None:
    """Block until every link in LINKS has a publisher and a subscriber, and ours connected."""
    master = rosgraph.Master("/slamperf_bridge")
    deadline = time.monotonic() + timeout
    missing: list[str] = list(LINKS)
    while time.monotonic() < deadline:
        if launch.poll() is not None or not rosgraph.is_master_online():
            raise BridgeError("roslaunch stopped during start-up (its errors are above)")
        publishers, subscribers, _ = master.getSystemState()
        pubs = {t for t, nodes in publishers if nodes}
        subs = {t for t, nodes in subscribers if nodes}
        missing = [t for t in LINKS if t not in pubs or t not in subs]
        if not missing and pub.get_num_connections() > 0 and sub.get_num_connections() > 0:
            time.sleep(1.0)  # the nodes' own connections follow their registration
            return
        time.sleep(0.2)
    raise BridgeError(f"A-LOAM's nodes not connected after {timeout:g} s: {', '.join(missing)}")


def start_launch() -> subprocess.Popen:
    """roslaunch (and with it the master) in its own process group, output into ours."""
    return subprocess.Popen(
        ["roslaunch", "--screen", LAUNCH],
        stdin=subprocess.DEVNULL,
        start_new_session=True,
    )


def stop_launch(launch: subprocess.Popen) -> None:
    """SIGINT (roslaunch stops its nodes and the master), then SIGKILL what is left."""
    if launch.poll() is None:
        os.killpg(launch.pid, signal.SIGINT)
        try:
            launch.wait(timeout=15)
        except subprocess.TimeoutExpired:
            os.killpg(launch.pid, signal.SIGKILL)
            launch.wait()


def run(seq: Path, out: Path, scan_timeout: float, start_timeout: float) -> None:
    times = np.loadtxt(seq / "times.txt", ndmin=1)
    if not (seq / "velodyne").is_dir():
        raise BridgeError(
            f"{seq / 'velodyne'}: not a folder in the container (a symbolic link that leads "
            "out of the sequence folder does not reach into the container)"
        )
    scans = sorted((seq / "velodyne").glob("*.bin"))
    if len(scans) != len(times):
        raise BridgeError(f"{len(scans)} scans in {seq / 'velodyne'} for {len(times)} times")
    launch = start_launch()
    try:
        deadline = time.monotonic() + start_timeout
        while not rosgraph.is_master_online():
            if launch.poll() is not None:
                raise BridgeError(f"roslaunch exited with code {launch.returncode} at start-up")
            if time.monotonic() > deadline:
                raise BridgeError(f"the ROS master did not start within {start_timeout:g} s")
            time.sleep(0.2)
        rospy.init_node("slamperf_bridge", disable_signals=True)
        mapped = Mapped()
        sub = rospy.Subscriber("/aft_mapped_to_init", Odometry, mapped.callback, queue_size=10)
        pub = rospy.Publisher("/velodyne_points", PointCloud2, queue_size=1)
        wait_graph(launch, pub, sub, max(1.0, deadline - time.monotonic()))
        print(f"bridge: A-LOAM is up; feeding {len(scans)} scans in lock step", flush=True)

        def alive() -> None:
            if launch.poll() is not None or not rosgraph.is_master_online():
                raise BridgeError("roslaunch stopped: a node died (its output is above)")

        rows = []
        start = time.perf_counter()
        for k, (t, scan) in enumerate(zip(times, scans, strict=True)):
            points = np.fromfile(scan, dtype="<f4").reshape(-1, 4)
            pub.publish(cloud(points, OFFSET + float(t)))
            try:
                msg = mapped.wait_for(OFFSET + float(t), scan_timeout, alive)
            except BridgeError as err:
                raise BridgeError(f"scan {k} ({scan.name}, t = {t:.6f} s): {err}") from None
            p, q = msg.pose.pose.position, msg.pose.pose.orientation
            stamp = msg.header.stamp.to_sec() - OFFSET  # A-LOAM's own stamp, back on times.txt
            rows.append(f"{stamp!r} {p.x!r} {p.y!r} {p.z!r} {q.x!r} {q.y!r} {q.z!r} {q.w!r}\n")
            if k % 50 == 0 or k == len(scans) - 1:
                print(f"bridge: scan {k + 1}/{len(scans)} mapped", flush=True)
        seconds = time.perf_counter() - start
        print(f"bridge: {len(rows)} scans mapped in {seconds:.2f} s", flush=True)
    finally:
        rospy.signal_shutdown("done")
        stop_launch(launch)
    write(out / "odometry.tum", "".join(rows))
    write(out / "timing.json", json.dumps({"frames": len(rows), "seconds": seconds}) + "\n")


def write(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sequence", type=Path)
    parser.add_argument("out", type=Path)
    args = parser.parse_args()
    # job.json (written by slamperf before the container starts) may set the timeouts.
    job_path = args.out / "job.json"
    job = json.loads(job_path.read_text()) if job_path.is_file() else {}
    try:
        run(
            args.sequence,
            args.out,
            float(job.get("scan_timeout_s", 60.0)),
            float(job.get("start_timeout_s", 60.0)),
        )
    except BridgeError as err:
        print(f"bridge: ERROR: {err}", file=sys.stderr, flush=True)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
