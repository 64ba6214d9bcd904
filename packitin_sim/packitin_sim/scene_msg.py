"""Scenes and object poses from PackItIn messages: the inverse of ros_util.scene_description.

ROS-free: messages are read by attribute. A SceneDescription carries the container's inner
size, pose and h_max but not its wall thickness, friction or colour, nor the objects' colours:
those come from the catalogue (the one every generated scene uses).
"""

from __future__ import annotations

import math

import numpy as np

from packitin_sim.catalogue import Catalogue, Container, ObjectSpec, load_catalogue
from packitin_sim.scene import PlacedObject, Scene

SHAPE_BOX, SHAPE_CYLINDER = 0, 1  # as in packitin_msgs/ObjectDescription


def pose_arrays(pose) -> tuple[np.ndarray, np.ndarray]:
    """(pos, unit quat w, x, y, z) of a Pose; ValueError when it is not a valid pose."""
    p, o = pose.position, pose.orientation
    pos = np.array([p.x, p.y, p.z], dtype=float)
    quat = np.array([o.w, o.x, o.y, o.z], dtype=float)
    norm = float(np.linalg.norm(quat))
    if not np.all(np.isfinite(pos)):
        raise ValueError(f"a pose has a non-finite position {pos.tolist()}")
    if not math.isfinite(norm) or norm < 1e-9:
        raise ValueError(f"a pose has a zero or non-finite quaternion {quat.tolist()}")
    return pos, quat / norm


def object_spec_from_description(description, catalogue: Catalogue | None = None) -> ObjectSpec:
    """An ObjectSpec from an ObjectDescription (validated; colour from the catalogue if known)."""
    size = [float(s) for s in description.size]
    if description.shape == SHAPE_BOX:
        shape = "box"
    elif description.shape == SHAPE_CYLINDER:
        shape, size = "cylinder", [size[0], size[2]]  # (radius, radius, height) on the wire
    else:
        raise ValueError(f"object {description.name!r}: unknown shape {description.shape}")
    entry = {"name": description.name, "shape": shape, "size": size,
             "mass": float(description.mass), "friction": float(description.friction)}
    if catalogue is not None and description.name in catalogue.names:
        entry["rgba"] = list(catalogue.get(description.name).rgba)
    return ObjectSpec.from_dict(entry, where="scene message")


def scene_from_description(msg, catalogue: Catalogue | None = None) -> Scene:
    """The Scene a SceneDescription describes; ValueError when it is malformed."""
    catalogue = catalogue or load_catalogue()
    try:
        pos, quat = pose_arrays(msg.container_pose)
    except ValueError as error:
        raise ValueError(f"scene {msg.scene_id!r}: container pose is not a valid pose "
                         f"({error})") from None
    template = catalogue.container
    container = Container.from_dict({
        "size": [float(s) for s in msg.container_size], "h_max": float(msg.h_max),
        "wall_thickness": template.wall_thickness, "friction": template.friction,
        "rgba": list(template.rgba), "pose": {"pos": pos.tolist(), "quat": quat.tolist()}},
        "scene message container")
    object_to_pack = object_spec_from_description(msg.object_to_pack, catalogue)
    specs = {object_to_pack.name: object_to_pack}
    placed = []
    for description in msg.objects:
        spec = object_spec_from_description(description, catalogue)
        if spec.name in specs:
            raise ValueError(f"object name {spec.name!r} repeats in the scene")
        specs[spec.name] = spec
        obj_pos, obj_quat = pose_arrays(description.pose)
        placed.append(PlacedObject(spec.name, tuple(obj_pos.tolist()), tuple(obj_quat.tolist())))
    seed = int(msg.seed)
    return Scene(scene_id=msg.scene_id or "from_message", seed=None if seed < 0 else seed,
                 container=container, object_specs=specs, object_to_pack=object_to_pack.name,
                 placed_objects=placed,
                 info={"source": "SceneDescription", "source_file": msg.source_file})


def poses_from_states(msg) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """name -> (pos, quat wxyz) of every object of an ObjectStateArray (not validated)."""
    poses = {}
    for state in msg.objects:
        p, o = state.pose.position, state.pose.orientation
        poses[state.name] = (np.array([p.x, p.y, p.z]), np.array([o.w, o.x, o.y, o.z]))
    return poses
