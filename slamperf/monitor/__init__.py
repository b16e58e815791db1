"""``slamperf monitor``: SLAM and the introspection model side by side in real time, alarms, scores."""
