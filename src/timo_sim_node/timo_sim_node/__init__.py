"""Plant of the Timoshenko manipulator twin.

:mod:`timo_sim_node.core` holds the ROS-free numerical model (grid, right-hand side, step,
energy; paper eqs. 2-7); the node module is a thin rclpy shell around it.
"""
