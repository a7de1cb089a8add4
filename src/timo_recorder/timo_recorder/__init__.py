"""Recorder of the twin: rosbag2-compatible MCAP bags, repair, and reading them back."""
