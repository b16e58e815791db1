# STAND-IN for docker/loam: NOT LOAM. Same entrypoint contract (docker/README.md), bash and
# awk from the base image; it records a made-up odometry (0.5 m per scan along the velodyne x
# axis) for two scans out of three, with each scan's times.txt stamp, as LOAM drops scans.
ARG BASE=localhost/slamperf-base:bookworm
FROM ${BASE}
COPY entrypoint.sh /usr/local/bin/slamperf-entrypoint
RUN chmod 0755 /usr/local/bin/slamperf-entrypoint
LABEL org.slamperf.backend="loam" org.slamperf.standin="true"
USER 65534:65534
ENTRYPOINT ["/usr/local/bin/slamperf-entrypoint"]
