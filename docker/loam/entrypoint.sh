#!/bin/bash
# slamperf entrypoint for A-LOAM: /data/sequence/velodyne (ro) -> /out/odometry.tum.
# The container has no network: ROS talks over loopback only. Everything ROS writes goes
# to /tmp (the root file system is read-only).
set -eo pipefail
export ROS_MASTER_URI=http://127.0.0.1:11311 ROS_IP=127.0.0.1 ROS_HOSTNAME=127.0.0.1
export ROS_HOME=/tmp/ros ROS_LOG_DIR=/tmp/ros/log HOME=/tmp/ros
mkdir -p "$ROS_LOG_DIR"
# shellcheck disable=SC1091
. /opt/catkin_ws/devel/setup.bash
# roslaunch finds aloam_velodyne through ROS_PACKAGE_PATH (its package.xml is in the source
# space); the catkin hook that would add it comes with the build tools, not in this image.
export ROS_PACKAGE_PATH=/opt/catkin_ws/src:/usr/share
exec python3 -u /opt/slamperf/bridge.py /data/sequence /out "$@"
