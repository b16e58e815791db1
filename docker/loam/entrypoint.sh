#!/bin/bash
# slamperf entrypoint for A-LOAM: /data/sequence/velodyne (ro) -> /out/odometry.tum
set -eo pipefail
. /opt/ros/noetic/setup.bash
. /opt/catkin_ws/devel/setup.bash
roscore &
core=$!
trap 'kill $core 2>/dev/null || true' EXIT
until rostopic list >/dev/null 2>&1; do sleep 0.5; done
roslaunch aloam_velodyne aloam_velodyne_HDL_64.launch rviz:=false &
sleep 3
python3 /opt/slamperf/bridge.py /data/sequence /out/odometry.tum
