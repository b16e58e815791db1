#!/bin/bash
# slamperf entrypoint for ORB-SLAM2 stereo_kitti: /data/sequence (ro) -> /out/CameraTrajectory.txt
set -euo pipefail
root=/opt/ORB_SLAM2
settings=$(python3 -c 'import json; print(json.load(open("/out/job.json"))["settings_file"])')
case $settings in
    /*) ;;
    *) settings="$root/Examples/Stereo/$settings" ;;
esac
echo "slamperf orbslam2 entrypoint: settings $settings"
cd /out  # stereo_kitti saves CameraTrajectory.txt into the working directory
exec "$root/Examples/Stereo/stereo_kitti" "$root/Vocabulary/ORBvoc.txt" "$settings" /data/sequence
