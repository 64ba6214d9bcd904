"""MuJoCo emulator of the Franka Panda, its vacuum pump and the OptiTrack mocap system; scene and world-model building reused by the other packages."""
