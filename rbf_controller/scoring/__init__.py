"""Scoring recorded bags of any controller: the `metrics` command (no ROS)."""
