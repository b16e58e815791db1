# ORB-SLAM2 stereo_kitti behind slamperf's entrypoint contract (docker/README.md).
# NOT built or run by the project's tests (its sources are on GitHub, unreachable there); the
# host-side parsing of its CameraTrajectory.txt is tested on a real ORB-SLAM2 output.
#   docker build -t slamperf-orbslam2 docker/orbslam2
ARG BASE=ubuntu:18.04
FROM ${BASE}
ARG PANGOLIN_REF=v0.6
ARG ORBSLAM2_REF=master
RUN apt-get update && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
        build-essential cmake git ca-certificates pkg-config python3 \
        libeigen3-dev libopencv-dev libglew-dev libgl1-mesa-dev libboost-dev \
    && rm -rf /var/lib/apt/lists/*
RUN git clone --depth 1 --branch "$PANGOLIN_REF" https://github.com/stevenlovegrove/Pangolin /opt/Pangolin \
    && cmake -S /opt/Pangolin -B /opt/Pangolin/build -DCMAKE_BUILD_TYPE=Release \
    && cmake --build /opt/Pangolin/build -j"$(nproc)" && cmake --install /opt/Pangolin/build
RUN git clone https://github.com/raulmur/ORB_SLAM2 /opt/ORB_SLAM2 \
    && cd /opt/ORB_SLAM2 && git checkout "$ORBSLAM2_REF" \
    # headless: stereo_kitti hard-codes the viewer on; newer compilers need <unistd.h>
    && sed -i 's/ORB_SLAM2::System::STEREO,true)/ORB_SLAM2::System::STEREO,false)/' Examples/Stereo/stereo_kitti.cc \
    && sed -i 's/#include<iostream>/#include<iostream>\n#include<unistd.h>/' include/System.h \
    && ./build.sh \
    && tar -C Vocabulary -xf Vocabulary/ORBvoc.txt.tar.gz
COPY entrypoint.sh /usr/local/bin/slamperf-entrypoint
RUN chmod 0755 /usr/local/bin/slamperf-entrypoint && useradd --uid 1000 slamperf
LABEL org.slamperf.backend="orbslam2"
USER 1000:1000
ENTRYPOINT ["/usr/local/bin/slamperf-entrypoint"]
