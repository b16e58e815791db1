#!/bin/bash
# STAND-IN for the LOAM entrypoint (docker/loam/entrypoint.sh): same inputs and outputs, no
# SLAM. Writes /out/odometry.tum (stamp tx ty tz qx qy qz qw) for scans i with i % 3 != 2.
set -euo pipefail
seq=/data/sequence
echo "loam-standin: this is a stand-in, not LOAM"
[[ -r /out/job.json ]] || { echo "loam-standin: /out/job.json missing" >&2; exit 64; }
scans=$(find "$seq/velodyne" -name '*.bin' | wc -l)
echo "loam-standin: $scans scans"
awk '{ if ((NR - 1) % 3 != 2) printf "%s %.6f 0 0 0 0 0 1\n", $1, 0.5 * (NR - 1) }' \
    "$seq/times.txt" > /out/odometry.tum
echo "loam-standin: wrote $(wc -l < /out/odometry.tum) poses"
