# A-LOAM behind slamperf's entrypoint contract (docker/README.md).
# NOT built or run by the project's tests (ROS images and the A-LOAM sources are unreachable
# there); the host-side parsing and timestamp alignment of odometry.tum is tested on a
# LOAM-style recording.
#   docker build -t slamperf-loam docker/loam
ARG BASE=ros:noetic-ros-base
FROM ${BASE}
RUN apt-get update && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
        git ca-certificates libceres-dev libpcl-dev ros-noetic-pcl-ros ros-noetic-tf \
        ros-noetic-cv-bridge python3-numpy \
    && rm -rf /var/lib/apt/lists/*
RUN mkdir -p /opt/catkin_ws/src && cd /opt/catkin_ws/src \
    && git clone --depth 1 https://github.com/HKUST-Aerial-Robotics/A-LOAM \
    && cd /opt/catkin_ws && . /opt/ros/noetic/setup.sh && catkin_make -DCMAKE_BUILD_TYPE=Release
COPY entrypoint.sh /usr/local/bin/slamperf-entrypoint
COPY bridge.py /opt/slamperf/bridge.py
RUN chmod 0755 /usr/local/bin/slamperf-entrypoint && useradd --uid 1000 --create-home slamperf
LABEL org.slamperf.backend="loam"
USER 1000:1000
ENV ROS_HOME=/tmp/ros ROS_LOG_DIR=/tmp/ros/log
ENTRYPOINT ["/usr/local/bin/slamperf-entrypoint"]
