"""A Scene from a packitin_msgs/SceneDescription (the inverse of ros_util.scene_description).

ROS-free: the message is read by attribute, so any object with the same fields will do.
The message does not carry the container's wall thickness, friction and colour, nor the
objects' colours: those come from the catalogue's container (the one every generated scene
uses) and the catalogue default colour.
"""

from __future__ import annotations

import math

import numpy as np

from packitin_sim.catalogue import Catalogue, Container, ObjectSpec, load_catalogue
from packitin_sim.scene import PlacedObject, Scene

SHAPE_BOX, SHAPE_CYLINDER = 0, 1  # as in packitin_msgs/ObjectDescription


def _pose(pose) -> tuple[tuple, tuple]:
    p, o = pose.position, pose.orientation
    quat = np.array([o.w, o.x, o.y, o.z], dtype=float)
    norm = float(np.linalg.norm(quat))
    if not math.isfinite(norm) or norm < 1e-9:
        raise ValueError(f"a pose has a zero or non-finite quaternion {quat.tolist()}")
    pos = (float(p.x), float(p.y), float(p.z))
    if not all(math.isfinite(v) for v in pos):
        raise ValueError(f"a pose has a non-finite position {pos}")
    return pos, tuple(float(q) for q in quat / norm)


def _object_spec(description) -> ObjectSpec:
    size = [float(s) for s in description.size]
    if description.shape == SHAPE_BOX:
        return ObjectSpec.from_dict(dict(name=description.name, shape="box", size=size,
                                         mass=float(description.mass),
                                         friction=float(description.friction)),
                                    "SceneDescription")
    if description.shape == SHAPE_CYLINDER:
        return ObjectSpec.from_dict(dict(name=description.name, shape="cylinder",
                                         size=[size[0], size[2]], mass=float(description.mass),
                                         friction=float(description.friction)),
                                    "SceneDescription")
    raise ValueError(f"object {description.name!r}: unknown shape {description.shape}")


def scene_from_description(msg, catalogue: Catalogue | None = None) -> Scene:
    """The Scene a SceneDescription describes; raises ValueError when it is malformed."""
    template = (catalogue or load_catalogue()).container
    pos, quat = _pose(msg.container_pose)
    size = tuple(float(s) for s in msg.container_size)
    if len(size) != 3 or not all(math.isfinite(s) and s > 0 for s in size):
        raise ValueError(f"container_size must be 3 positive numbers, got {list(size)}")
    if not (math.isfinite(msg.h_max) and msg.h_max > 0):
        raise ValueError(f"h_max must be positive, got {msg.h_max}")
    container = Container(size=size, wall_thickness=template.wall_thickness,
                          h_max=float(msg.h_max), pos=pos, quat=quat,
                          friction=template.friction, rgba=template.rgba)
    held = _object_spec(msg.object_to_pack)
    specs = {held.name: held}
    placed = []
    for description in msg.objects:
        spec = _object_spec(description)
        if spec.name in specs:
            raise ValueError(f"object name {spec.name!r} repeats in the scene")
        specs[spec.name] = spec
        placed.append(PlacedObject(spec.name, *_pose(description.pose)))
    seed = int(msg.seed)
    return Scene(scene_id=msg.scene_id, seed=None if seed < 0 else seed, container=container,
                 object_specs=specs, object_to_pack=held.name, placed_objects=placed,
                 info={"source": "SceneDescription", "source_file": msg.source_file})
