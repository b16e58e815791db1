# STAND-IN for docker/orbslam2: NOT ORB-SLAM2. It obeys the same entrypoint contract (see
# docker/README.md) with bash and awk from the base image, and writes a made-up constant-speed
# trajectory, so that the container plumbing (mounts, user, no network, logs, exit codes,
# timeouts, alignment after a "reset") is tested for real where ORB-SLAM2 cannot be built.
ARG BASE=localhost/slamperf-base:bookworm
FROM ${BASE}
COPY entrypoint.sh /usr/local/bin/slamperf-entrypoint
RUN chmod 0755 /usr/local/bin/slamperf-entrypoint
LABEL org.slamperf.backend="orbslam2" org.slamperf.standin="true"
USER 65534:65534
ENTRYPOINT ["/usr/local/bin/slamperf-entrypoint"]
