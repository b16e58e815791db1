# TEST PROBE, not a SLAM system: reports, from inside a container started by slamperf's
# container runtime (slamperf.slam.runtimes.run_docker), what the job sees — its user, which
# mounts and file systems are writable, its network interfaces and its cgroup limits — so that
# tests/test_slam_containers.py can check the isolation from the inside. Base image only.
ARG BASE=localhost/slamperf-base:bookworm
FROM ${BASE}
COPY probe.sh /usr/local/bin/slamperf-probe
RUN chmod 0755 /usr/local/bin/slamperf-probe
LABEL org.slamperf.test-probe="true"
USER 65534:65534
ENTRYPOINT ["/usr/local/bin/slamperf-probe"]
