"""Scenes and object poses from PackItIn messages (the inverse of packitin_sim.ros_util's)."""

from __future__ import annotations

import math

import numpy as np

from packitin_sim.catalogue import Catalogue, Container, ObjectSpec
from packitin_sim.ros_util import from_pose
from packitin_sim.scene import PlacedObject, Scene


def object_spec_from_description(description, catalogue: Catalogue | None = None) -> ObjectSpec:
    """An ObjectSpec from an ObjectDescription (validated; colour from the catalogue if known)."""
    from packitin_msgs.msg import ObjectDescription

    size = [float(s) for s in description.size]
    if description.shape == ObjectDescription.SHAPE_BOX:
        shape, size = "box", size
    elif description.shape == ObjectDescription.SHAPE_CYLINDER:
        shape, size = "cylinder", [size[0], size[2]]  # (radius, radius, height) on the wire
    else:
        raise ValueError(f"object {description.name!r}: unknown shape {description.shape}")
    entry = {"name": description.name, "shape": shape, "size": size,
             "mass": float(description.mass), "friction": float(description.friction)}
    if catalogue is not None and description.name in catalogue.names:
        entry["rgba"] = list(catalogue.get(description.name).rgba)
    return ObjectSpec.from_dict(entry, where="scene message")


def scene_from_description(msg, catalogue: Catalogue) -> Scene:
    """A Scene from a SceneDescription message.

    The message carries the container's inner size, pose and h_max but not its wall thickness,
    friction or colour: those come from the catalogue. Raises ValueError on a malformed message.
    """
    pos, quat = from_pose(msg.container_pose)
    norm = float(np.linalg.norm(quat))
    if not (np.all(np.isfinite(pos)) and math.isfinite(norm) and norm > 1e-9):
        raise ValueError(f"scene {msg.scene_id!r}: container pose is not a valid pose")
    template = catalogue.container
    container = Container.from_dict({
        "size": [float(s) for s in msg.container_size], "h_max": float(msg.h_max),
        "wall_thickness": template.wall_thickness, "friction": template.friction,
        "rgba": list(template.rgba),
        "pose": {"pos": pos.tolist(), "quat": (quat / norm).tolist()}}, "scene message container")
    object_to_pack = object_spec_from_description(msg.object_to_pack, catalogue)
    specs = {object_to_pack.name: object_to_pack}
    placed = []
    for description in msg.objects:
        spec = object_spec_from_description(description, catalogue)
        specs[spec.name] = spec
        obj_pos, obj_quat = from_pose(description.pose)
        placed.append(PlacedObject(spec.name, tuple(obj_pos.tolist()), tuple(obj_quat.tolist())))
    return Scene(scene_id=msg.scene_id or "from_message", seed=None if msg.seed < 0 else msg.seed,
                 container=container, object_specs=specs, object_to_pack=object_to_pack.name,
                 placed_objects=placed)


def poses_from_states(msg) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """name -> (pos, quat wxyz) of every object of an ObjectStateArray."""
    return {state.name: from_pose(state.pose) for state in msg.objects}
