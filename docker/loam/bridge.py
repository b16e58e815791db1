"""Feed KITTI scans to A-LOAM and record its mapped odometry (runs inside docker/loam).

Publishes /data/sequence/velodyne/NNNNNN.bin as sensor_msgs/PointCloud2 on /velodyne_points,
stamped with the scan's times.txt entry plus OFFSET (ROS treats time 0 as unset), 10 Hz, and writes every
/aft_mapped_to_init message as one TUM row `stamp tx ty tz qx qy qz qw` (A-LOAM's world frame
is the first scan's velodyne frame). LOAM drops scans while mapping is busy: fewer rows than
scans is expected; slamperf aligns them by timestamp.
"""

import sys
import time
from pathlib import Path

import numpy as np
import rospy
from nav_msgs.msg import Odometry
from sensor_msgs import point_cloud2
from sensor_msgs.msg import PointField
from std_msgs.msg import Header

OFFSET = 1000.0  # seconds added to times.txt stamps on publishing, removed on recording


def main(seq_dir: str, out_path: str) -> None:
    seq = Path(seq_dir)
    times = np.loadtxt(seq / "times.txt", ndmin=1)
    scans = sorted((seq / "velodyne").glob("*.bin"))
    rospy.init_node("slamperf_bridge")
    pub = rospy.Publisher("/velodyne_points", point_cloud2.PointCloud2, queue_size=2)
    out = open(out_path, "w")  # noqa: SIM115 (closed after the last scan)

    def record(msg: Odometry) -> None:
        p, q = msg.pose.pose.position, msg.pose.pose.orientation
        stamp = msg.header.stamp.to_sec() - OFFSET
        out.write(f"{stamp:.9f} {p.x} {p.y} {p.z} {q.x} {q.y} {q.z} {q.w}\n")

    rospy.Subscriber("/aft_mapped_to_init", Odometry, record, queue_size=100)
    fields = [PointField(n, 4 * i, PointField.FLOAT32, 1) for i, n in enumerate("xyz")]
    fields.append(PointField("intensity", 12, PointField.FLOAT32, 1))
    for t, scan in zip(times, scans, strict=True):
        points = np.fromfile(scan, dtype=np.float32).reshape(-1, 4)
        header = Header(stamp=rospy.Time.from_sec(OFFSET + float(t)), frame_id="velodyne")
        pub.publish(point_cloud2.create_cloud(header, fields, points.tolist()))
        print(f"published {scan.name} at {t:.6f}", flush=True)
        time.sleep(0.1)
    time.sleep(3.0)  # let mapping finish the last scans
    out.close()


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
