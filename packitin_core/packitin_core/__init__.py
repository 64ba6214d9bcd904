"""The world model every PackItIn node shares; ROS-free but for ros_util and the message writers."""
