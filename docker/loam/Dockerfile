# A-LOAM (HKUST-Aerial-Robotics/A-LOAM) behind slamperf's entrypoint contract (docker/README.md),
# built on the project's local Debian 12 base from Debian's own ROS 1 packages (catkin, roscpp,
# PCL 1.13, Ceres 2.1; no /opt/ros). Build with docker/build.sh loam (context docker/):
#   podman build --network host -v VENDOR:/vendor:ro --build-arg BASE=localhost/slamperf-base:bookworm \
#       --build-arg SOURCE=vendor|git -f docker/loam/Dockerfile -t localhost/slamperf-loam:latest docker
# Two stages: the build dependencies (libpcl-dev alone pulls VTK, Qt and a JDK: ~3.8 GB) stay in
# the first; the image holds the catkin devel space and only the packages its binaries link.
ARG BASE=localhost/slamperf-base:bookworm

FROM ${BASE} AS build
# First and largest layer: the build dependencies, cached while iterating.
RUN apt-get update && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
        build-essential cmake patch catkin python3-catkin-pkg \
        libroscpp-dev librosbag-dev libtf-dev libcv-bridge-dev libimage-transport-dev \
        libpcl-conversions-dev libpcl-dev libceres-dev libopencv-dev \
        libgeometry-msgs-dev libnav-msgs-dev libsensor-msgs-dev libstd-msgs-dev \
        python3-rospy python3-roslaunch python3-rosmaster rosout python3-numpy \
        python3-sensor-msgs python3-nav-msgs python3-std-msgs \
    && rm -rf /var/lib/apt/lists/*

# SOURCE=git clones upstream: git and the host's CA bundle (mounted by docker/build.sh).
ARG SOURCE=vendor
RUN if [ "$SOURCE" = git ]; then \
        apt-get update && apt-get install -y --no-install-recommends git ca-certificates \
        && rm -rf /var/lib/apt/lists/* \
        && if [ -r /run/host-ca.crt ]; then git config --system http.sslCAInfo /run/host-ca.crt; fi; \
    fi

ARG ALOAM_COMMIT=e51f88c12b483ce42dfa219783712c7234dc8c08
ARG ALOAM_SHA256=de236accf61a24e60ce65581c161388cc73c1cdb24a43dc959ce96e3c2687f39
COPY common/source.sh /opt/slamperf/source.sh
COPY loam/patches /opt/slamperf/patches
# A-LOAM has no install rules: its nodes run from the devel space (lib/) with the package
# folder (package.xml) in src/. --as-needed: the nodes link the PCL libraries they use, not
# all of PCL (whose visualisation module would bring VTK and Qt into the image).
RUN bash /opt/slamperf/source.sh A-LOAM "$ALOAM_COMMIT" "$ALOAM_SHA256" \
        https://github.com/HKUST-Aerial-Robotics/A-LOAM /opt/catkin_ws/src/A-LOAM /opt/slamperf/patches \
    && cd /opt/catkin_ws \
    && catkin_make -DCMAKE_BUILD_TYPE=Release -DPYTHON_EXECUTABLE=/usr/bin/python3 \
        -DCATKIN_ENABLE_TESTING=OFF -DCMAKE_EXE_LINKER_FLAGS=-Wl,--as-needed \
    && rm -rf /opt/catkin_ws/build
# The packages of the libraries the three nodes link directly (their NEEDED entries); apt adds
# what those need. kittiHelper (upstream's KITTI-to-rosbag tool, unused here) is not shipped.
RUN cd /opt/catkin_ws/devel/lib/aloam_velodyne && rm kittiHelper \
    && for node in ascanRegistration alaserOdometry alaserMapping; do \
           for lib in $(readelf -d "$node" | sed -n 's/.*Shared library: \[\(.*\)\]/\1/p'); do \
               path=$(ldd "$node" | awk -v lib="$lib" '$1 == lib {print $3}'); \
               real=$(readlink -f "$path"); \
               dpkg -S "$real" 2>/dev/null || dpkg -S "${real#/usr}" 2>/dev/null || dpkg -S "$path"; \
           done; \
       done | cut -d: -f1 | sort -u > /opt/catkin_ws/runtime-packages.txt \
    && cat /opt/catkin_ws/runtime-packages.txt

FROM ${BASE}
COPY --from=build /opt/catkin_ws/runtime-packages.txt /opt/slamperf/runtime-packages.txt
# The packages of the libraries the nodes link (listed in the build stage), ROS's Python side for the
# master, roslaunch and the bridge, and coreutils' stdbuf (in the base already).
RUN apt-get update && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
        $(cat /opt/slamperf/runtime-packages.txt) \
        python3-rospy python3-roslaunch python3-rosmaster rosout python3-numpy \
        python3-sensor-msgs python3-nav-msgs python3-std-msgs \
    && rm -rf /var/lib/apt/lists/*
COPY --from=build /opt/catkin_ws /opt/catkin_ws
COPY loam/entrypoint.sh /usr/local/bin/slamperf-entrypoint
COPY loam/bridge.py loam/aloam.launch /opt/slamperf/
RUN chmod 0755 /usr/local/bin/slamperf-entrypoint && useradd --uid 1000 --create-home slamperf \
    && for node in ascanRegistration alaserOdometry alaserMapping; do \
           ldd /opt/catkin_ws/devel/lib/aloam_velodyne/$node | grep 'not found' && exit 1; true; \
       done
ARG ALOAM_COMMIT=e51f88c12b483ce42dfa219783712c7234dc8c08
LABEL org.slamperf.backend="loam" org.slamperf.version="A-LOAM ${ALOAM_COMMIT}"
USER 1000:1000
ENV ROS_HOME=/tmp/ros ROS_LOG_DIR=/tmp/ros/log PYTHONUNBUFFERED=1
ENTRYPOINT ["/usr/local/bin/slamperf-entrypoint"]
