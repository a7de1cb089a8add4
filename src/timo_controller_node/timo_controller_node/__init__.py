"""ROS 2 controller node of the Timoshenko manipulator twin; the ROS-free math is in ``core``."""
