"""slamperf: learn how well a SLAM system will do on each frame, from raw sensor data."""

__version__ = "0.1.0"
