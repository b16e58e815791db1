#!/bin/bash
# STAND-IN for the ORB-SLAM2 entrypoint (docker/orbslam2/entrypoint.sh): same inputs and
# outputs, no SLAM. Knobs (environment): STANDIN_DROP_FIRST=k writes rows for frames k..N-1
# only, as ORB-SLAM2's saver does after a reset; STANDIN_SLEEP_S=s sleeps before writing;
# STANDIN_EXIT_CODE=c fails with exit code c.
set -euo pipefail
seq=/data/sequence
job=/out/job.json
echo "orbslam2-standin: this is a stand-in, not ORB-SLAM2"
[[ -r $job ]] || { echo "orbslam2-standin: $job missing" >&2; exit 64; }
n=$(sed -n 's/.*"n_frames": *\([0-9]*\).*/\1/p' "$job")
settings=$(sed -n 's/.*"settings_file": *"\([^"]*\)".*/\1/p' "$job")
left=$(find "$seq/image_0" -name '*.png' | wc -l)
right=$(find "$seq/image_1" -name '*.png' | wc -l)
echo "orbslam2-standin: job n_frames=$n settings=$settings image_0=$left image_1=$right uid=$(id -u)"
[[ $left == "$n" && $right == "$n" ]] || { echo "orbslam2-standin: image counts differ" >&2; exit 65; }
if touch "$seq/.probe" 2>/dev/null; then echo "orbslam2-standin: sequence is WRITABLE"; else echo "orbslam2-standin: sequence is read-only"; fi
if touch /.probe 2>/dev/null; then echo "orbslam2-standin: root file system is WRITABLE"; else echo "orbslam2-standin: root file system is read-only"; fi
ifaces=$(awk -F: 'NR > 2 {gsub(/ /, "", $1); printf "%s ", $1}' /proc/net/dev)
echo "orbslam2-standin: network interfaces: ${ifaces}"
if [[ -r /sys/fs/cgroup/cpu.max ]]; then  # cgroup v2
    limits="cpu.max=$(cat /sys/fs/cgroup/cpu.max) memory.max=$(cat /sys/fs/cgroup/memory.max)"
else  # cgroup v1
    limits="cpu.cfs_quota_us=$(cat /sys/fs/cgroup/cpu/cpu.cfs_quota_us 2>/dev/null)"
    limits+=" memory.limit_in_bytes=$(cat /sys/fs/cgroup/memory/memory.limit_in_bytes 2>/dev/null)"
fi
echo "orbslam2-standin: limits $limits"
sleep "${STANDIN_SLEEP_S:-0}"
if [[ -n ${STANDIN_EXIT_CODE:-} ]]; then
    echo "orbslam2-standin: failing with exit code $STANDIN_EXIT_CODE as asked" >&2
    exit "$STANDIN_EXIT_CODE"
fi
awk -v n="$n" -v drop="${STANDIN_DROP_FIRST:-0}" 'BEGIN {
    for (i = drop; i < n; i++) printf "1 0 0 0 0 1 0 0 0 0 1 %.6f\n", 0.5 * (i - drop)
}' > /out/CameraTrajectory.txt
echo "orbslam2-standin: wrote $((n - ${STANDIN_DROP_FIRST:-0})) rows"
