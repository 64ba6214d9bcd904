"""Offscreen renders of a world to PNG (MuJoCo's renderer; EGL, so no display is needed)."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
from PIL import Image

from packitin_core import panda


def render(model: mujoco.MjModel, data: mujoco.MjData, camera: str = "overhead",
           width: int = 640, height: int = 480, show_robot: bool | None = None) -> np.ndarray:
    """An RGB image (height, width, 3) from a named camera of the model.

    show_robot: draw the arm and the tool; default False for the overhead camera (a view of
    the container and its contents, like the paper's scene figure) and True otherwise.
    """
    if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera) < 0:
        cameras = [model.camera(i).name for i in range(model.ncam)]
        raise ValueError(f"no camera named {camera!r}; the model has {cameras}")
    if not (16 <= width <= 4096 and 16 <= height <= 4096):
        raise ValueError(f"image size {width}x{height} outside 16..4096")
    # The offscreen buffer limits the size: enlarge it when asked for a bigger image.
    model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
    model.vis.global_.offheight = max(model.vis.global_.offheight, height)
    options = mujoco.MjvOption()
    if show_robot is None:
        show_robot = camera != "overhead"
    options.geomgroup[panda.ROBOT_GROUP] = int(show_robot)
    with mujoco.Renderer(model, height, width) as renderer:
        renderer.update_scene(data, camera=camera, scene_option=options)
        return renderer.render().copy()


def render_png(model: mujoco.MjModel, data: mujoco.MjData, path: str | Path,
               camera: str = "overhead", width: int = 640, height: int = 480,
               show_robot: bool | None = None) -> Path:
    path = Path(path)
    image = render(model, data, camera, width, height, show_robot)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(image).save(path)
    return path
