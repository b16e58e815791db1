"""Synthetic KITTI-odometry-format sequences of a procedural street (``slamperf synth``)."""
