# slamperf's own image: the `orbslam3` (pyorbslam3) and `kiss-icp` SLAM backends, no torch.
#
# The base image is a build argument so that it builds from a locally made base where no
# registry is reachable (tests/services/base_image.sh: debootstrap + podman import):
#
#   podman build --network host \
#       -v /etc/ssl/certs/ca-certificates.crt:/run/host-ca.crt:ro \
#       --build-arg BASE=localhost/slamperf-base:bookworm -t localhost/slamperf:latest .
#
# Runs as `slamperf slam run --runtime podman` does it: the job command
# (python -m slamperf.slam.worker BACKEND ...) with the sequence read-only at /data/sequence
# and /out as the only writable mount.
ARG BASE=localhost/slamperf-base:bookworm
FROM ${BASE}

# python3 and the shared libraries pyorbslam3's C++ core links against (GL/X11 for its
# optional viewer, loaded even when the viewer is off).
RUN apt-get update \
    && apt-get install -y --no-install-recommends \
        python3 python3-venv ca-certificates \
        libgl1 libglx0 libopengl0 libegl1 libsm6 libice6 libx11-6 libxext6 \
    && rm -rf /var/lib/apt/lists/*

ENV VIRTUAL_ENV=/opt/venv PATH=/opt/venv/bin:$PATH PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_NO_CACHE_DIR=1 PYTHONDONTWRITEBYTECODE=1
# PIP_CERT: the host's CA bundle, mounted at build time (see above); pip also works without
# it where the default trust store reaches PyPI.
ARG PIP_CERT=/run/host-ca.crt
RUN python3 -m venv /opt/venv \
    && if [ -r "$PIP_CERT" ]; then export PIP_CERT; else unset PIP_CERT; fi \
    && pip install "numpy>=1.26" "scipy>=1.11" "pandas>=2.1" "pyyaml>=6" "tqdm>=4.66" "jsonschema>=4.18" \
        "opencv-python-headless>=4.8" "pyorbslam3>=0.1.1" "kiss-icp>=1.0" "setuptools>=68"

COPY pyproject.toml README.md /src/
COPY slamperf /src/slamperf
RUN if [ -r "$PIP_CERT" ]; then export PIP_CERT; else unset PIP_CERT; fi \
    && pip install --no-deps --no-build-isolation /src \
    && python -c "import slamperf.slam.worker, pyorbslam3, kiss_icp"

RUN useradd --uid 1000 --create-home slamperf
USER 1000:1000
WORKDIR /home/slamperf
CMD ["python", "-m", "slamperf.slam.worker", "--help"]
