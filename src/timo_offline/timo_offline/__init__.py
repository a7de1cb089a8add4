"""Offline runs of the twin, without ROS: scenario files (:mod:`.scenario`) and the
one-process closed loop (:mod:`.closed_loop`), the reference the ROS graph is tested against."""
