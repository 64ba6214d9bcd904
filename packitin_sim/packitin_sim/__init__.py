"""The MuJoCo emulator of the Franka Panda, its vacuum pump and the OptiTrack mocap system, and
the scene generator."""

import os

# Renders work headless (no display on robots' PCs, CI or servers): MuJoCo picks its OpenGL
# backend when it is first imported, so choose EGL before anyone imports it.
os.environ.setdefault("MUJOCO_GL", "egl")
