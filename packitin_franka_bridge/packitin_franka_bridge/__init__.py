"""Bridge from the PackItIn graph to a real Franka Panda under franka_ros2."""
