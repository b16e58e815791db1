#!/bin/bash
# Test probe (see Dockerfile): print what the job sees, write /out/probe.txt, then honour
# PROBE_SLEEP_S (seconds to sleep) and PROBE_EXIT_CODE (exit with it).
set -euo pipefail
echo "probe: uid=$(id -u) gid=$(id -g)"
echo "probe: sequence files: $(find /data/sequence -type f | wc -l)"
if touch /data/sequence/.probe 2>/dev/null; then echo "probe: sequence WRITABLE"; else echo "probe: sequence read-only"; fi
if touch /.probe 2>/dev/null; then echo "probe: root WRITABLE"; else echo "probe: root read-only"; fi
if touch /tmp/.probe 2>/dev/null; then echo "probe: tmp writable"; else echo "probe: tmp READ-ONLY"; fi
echo "probe: interfaces: $(awk -F: 'NR > 2 {gsub(/ /, "", $1); printf "%s ", $1}' /proc/net/dev)"
if [[ -r /sys/fs/cgroup/cpu.max ]]; then # cgroup v2
    echo "probe: limits cpu.max=$(cat /sys/fs/cgroup/cpu.max) memory.max=$(cat /sys/fs/cgroup/memory.max)"
else # cgroup v1
    echo "probe: limits cpu.cfs_quota_us=$(cat /sys/fs/cgroup/cpu/cpu.cfs_quota_us 2>/dev/null)" \
        "memory.limit_in_bytes=$(cat /sys/fs/cgroup/memory/memory.limit_in_bytes 2>/dev/null)"
fi
echo "seen by the probe" >/out/probe.txt
sleep "${PROBE_SLEEP_S:-0}"
if [[ -n ${PROBE_EXIT_CODE:-} ]]; then
    echo "probe: exiting with code $PROBE_EXIT_CODE as asked" >&2
    exit "$PROBE_EXIT_CODE"
fi
