# ORB-SLAM2 (stereo) with slamperf's headless driver, on the project's local Debian 12 base.
#
#   docker/build.sh orbslam2    (context docker/; -> localhost/slamperf-orbslam2:latest)
#
# Sources: SOURCE=vendor (default) takes the pinned snapshots from /vendor (mounted by
# docker/build.sh), SOURCE=git clones the same commits (needs network); either way
# common/source.sh checks them and applies orbslam2/patches/*.patch (first line: the reason).
# Debian 12's OpenCV 4.6, Eigen 3.4 and GLEW; Pangolin v0.6 from source (ORB-SLAM2's viewer code
# links it; the viewer is never started, so no display is needed). The build stage's ~1 GiB
# of compilers and -dev packages stays behind: the runtime stage installs only the packages
# whose shared libraries the binaries load (found with ldd at build time).
#
# Run as slamperf does (backends/orbslam2.py): slamperf-orbslam2 --vocabulary FILE
# --settings FILE --sequence /data/sequence --out /out [--pace].
ARG BASE=localhost/slamperf-base:bookworm
FROM ${BASE} AS build
ARG SOURCE=vendor
ENV SOURCE=${SOURCE}
RUN apt-get update \
    && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
        build-essential cmake pkg-config ca-certificates git patch \
        libeigen3-dev libopencv-dev libglew-dev libgl-dev libegl-dev libx11-dev libpng-dev \
    && rm -rf /var/lib/apt/lists/*
COPY common/source.sh /usr/local/bin/slamperf-source

# Pangolin v0.6: only its GUI core (video/ffmpeg, python, image codecs, examples, tools and
# tests off; ffmpeg 5 breaks its video module).
RUN slamperf-source Pangolin dd801d244db3a8e27b7fe8020cd751404aa818fd \
        21ea5906e8365284eddcc528ce106e40d29247a584aa786aba77ba3cdf603d0a \
        https://github.com/stevenlovegrove/Pangolin /src/Pangolin \
    && cmake -S /src/Pangolin -B /src/Pangolin/build -DCMAKE_BUILD_TYPE=Release \
        -DCMAKE_INSTALL_PREFIX=/opt/orbslam2 \
        -DBUILD_TESTS=OFF -DBUILD_TOOLS=OFF -DBUILD_EXAMPLES=OFF \
        -DBUILD_PANGOLIN_VIDEO=OFF -DBUILD_PANGOLIN_FFMPEG=OFF -DBUILD_PANGOLIN_PYTHON=OFF \
        -DBUILD_PYPANGOLIN_MODULE=OFF -DBUILD_PANGOLIN_LIBPNG=OFF -DBUILD_PANGOLIN_LIBJPEG=OFF \
        -DBUILD_PANGOLIN_LIBTIFF=OFF -DBUILD_PANGOLIN_LIBOPENEXR=OFF -DBUILD_PANGOLIN_ZSTD=OFF \
        -DBUILD_PANGOLIN_LZ4=OFF \
    && cmake --build /src/Pangolin/build -j"$(nproc)" \
    && cmake --install /src/Pangolin/build \
    && rm -rf /src/Pangolin

# ORB-SLAM2 and its bundled DBoW2 and g2o, patched for GCC 12 / OpenCV 4 / Eigen 3.4.
COPY orbslam2/patches /src/patches
RUN slamperf-source ORB_SLAM2 f2e6f51cdc8d067655d90a78c06261378e07e8f3 \
        de5e031ee4c6e26b9ae517d2f6a38fdf1400babb4baf550c86ab5f9dca86f70f \
        https://github.com/raulmur/ORB_SLAM2 /src/ORB_SLAM2 /src/patches \
    && for lib in DBoW2 g2o; do \
        cmake -S /src/ORB_SLAM2/Thirdparty/$lib -B /src/ORB_SLAM2/Thirdparty/$lib/build \
            -DCMAKE_BUILD_TYPE=Release \
        && cmake --build /src/ORB_SLAM2/Thirdparty/$lib/build -j"$(nproc)" || exit 1; \
    done
# The library only (ORB-SLAM2's examples are replaced by the driver below). --as-needed: it
# links every OpenCV module; only those it uses (core, imgproc, features2d, calib3d, highgui
# for the viewer's window) stay load-time dependencies.
RUN cmake -S /src/ORB_SLAM2 -B /src/ORB_SLAM2/build -DCMAKE_BUILD_TYPE=Release \
        -DCMAKE_PREFIX_PATH=/opt/orbslam2 -DCMAKE_SHARED_LINKER_FLAGS=-Wl,--as-needed \
    && cmake --build /src/ORB_SLAM2/build --target ORB_SLAM2 -j"$(nproc)"

COPY orbslam2/CMakeLists.txt orbslam2/slamperf_orbslam2.cc /src/driver/
RUN cmake -S /src/driver -B /src/driver/build -DCMAKE_BUILD_TYPE=Release \
        -DCMAKE_PREFIX_PATH=/opt/orbslam2 -DORB_SLAM2_ROOT=/src/ORB_SLAM2 \
        -DCMAKE_EXE_LINKER_FLAGS=-Wl,--as-needed -DCMAKE_INSTALL_PREFIX=/opt/orbslam2 \
    && cmake --build /src/driver/build -j"$(nproc)" && cmake --install /src/driver/build \
    && mkdir -p /runtime/opt/orbslam2/lib /runtime/opt/orbslam2/bin \
    && cp -a /opt/orbslam2/bin/slamperf-orbslam2 /runtime/opt/orbslam2/bin/ \
    && cp -a /opt/orbslam2/lib/libpangolin.so* /src/ORB_SLAM2/lib/libORB_SLAM2.so \
        /src/ORB_SLAM2/Thirdparty/DBoW2/lib/libDBoW2.so /src/ORB_SLAM2/Thirdparty/g2o/lib/libg2o.so \
        /runtime/opt/orbslam2/lib/ \
    && LD_LIBRARY_PATH=/runtime/opt/orbslam2/lib ldd /runtime/opt/orbslam2/bin/* /runtime/opt/orbslam2/lib/* \
        | awk '/=> \// {print $3}' | grep -v '^/runtime/' | sort -u > /tmp/libs \
    && while read -r lib; do \
        dpkg -S "$lib" 2>/dev/null || dpkg -S "$(realpath "$lib")" 2>/dev/null \
            || dpkg -S "/usr$lib" 2>/dev/null || { echo "no package owns $lib" >&2; exit 1; }; \
    done </tmp/libs >/tmp/owners \
    && cut -d: -f1 /tmp/owners | sort -u > /runtime/packages.txt \
    && echo "runtime packages: $(tr '\n' ' ' </runtime/packages.txt)"

FROM ${BASE}
COPY --from=build /runtime/packages.txt /opt/orbslam2/packages.txt
RUN apt-get update \
    && DEBIAN_FRONTEND=noninteractive xargs -a /opt/orbslam2/packages.txt \
        apt-get install -y --no-install-recommends \
    && rm -rf /var/lib/apt/lists/*
COPY --from=build /runtime/opt/orbslam2 /opt/orbslam2
RUN echo /opt/orbslam2/lib >/etc/ld.so.conf.d/orbslam2.conf && ldconfig \
    && ln -s /opt/orbslam2/bin/slamperf-orbslam2 /usr/local/bin/slamperf-orbslam2 \
    && ! ldd /opt/orbslam2/bin/slamperf-orbslam2 | grep 'not found' \
    && slamperf-orbslam2 --help \
    && useradd --uid 1000 slamperf
LABEL org.slamperf.backend="orbslam2" \
    org.slamperf.version="ORB-SLAM2 f2e6f51cdc8d067655d90a78c06261378e07e8f3 (patches 0001-0006), Pangolin v0.6 dd801d244db3"
USER 1000:1000
CMD ["slamperf-orbslam2", "--help"]
