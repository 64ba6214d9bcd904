"""PackItIn messages to and from the core's data: scenes, object poses, insertion paths.

Reading is ROS-free (messages are read by attribute); writing imports the message types. A
SceneDescription carries the container's inner size, pose and h_max but not its wall
thickness, friction or colour, nor the objects' colours: those come from the catalogue (the one
every generated scene uses).
"""

from __future__ import annotations

import math

import numpy as np

from packitin_core.catalogue import Catalogue, Container, ObjectSpec, load_catalogue
from packitin_core.paths import InsertionPath
from packitin_core.poses import check_pose
from packitin_core.scene import PlacedObject, Scene

SHAPE_BOX, SHAPE_CYLINDER = 0, 1  # as in packitin_msgs/ObjectDescription


def pose_arrays(pose) -> tuple[np.ndarray, np.ndarray]:
    """(pos, unit quat w, x, y, z) of a Pose; PoseError (a ValueError) when it is not a valid
    pose (any non-zero quaternion is normalised)."""
    p, o = pose.position, pose.orientation
    return check_pose("a pose", (p.x, p.y, p.z), (o.w, o.x, o.y, o.z), tolerance=math.inf)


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


# ---- writing -------------------------------------------------------------------------------
def _to_pose(pos, quat):
    from packitin_core.ros_util import to_pose

    return to_pose(pos, quat)


def object_description(spec, pos=(0.0, 0.0, 0.0), quat=(1.0, 0.0, 0.0, 0.0)):
    """An ObjectDescription message from a catalogue ObjectSpec."""
    from packitin_msgs.msg import ObjectDescription

    shape = ObjectDescription.SHAPE_BOX if spec.shape == "box" else ObjectDescription.SHAPE_CYLINDER
    return ObjectDescription(name=spec.name, shape=shape, size=[float(s) for s in spec.size_xyz],
                             mass=float(spec.mass), friction=float(spec.friction),
                             pose=_to_pose(pos, quat))


def scene_description(scene, source_file: str = ""):
    """A SceneDescription message of a Scene (the nominal one: what the models know)."""
    from packitin_msgs.msg import SceneDescription

    container = scene.container
    msg = SceneDescription(scene_id=scene.scene_id, seed=-1 if scene.seed is None else scene.seed,
                           source_file=source_file, h_max=float(container.h_max))
    msg.container_pose = _to_pose(container.pos, container.quat)
    msg.container_size = [float(s) for s in container.size]
    msg.object_to_pack = object_description(scene.object_to_pack_spec)
    msg.objects = [object_description(scene.spec(p.name), p.pos, p.quat)
                   for p in scene.placed_objects]
    return msg


def insertion_path_to_msg(path: InsertionPath, reached_base: bool = False,
                          max_push: float = 0.0, search_time: float = 0.0):
    """A packitin_msgs/InsertionPath of a path (and what the search that found it says)."""
    from geometry_msgs.msg import Point, Vector3

    from packitin_msgs.msg import InsertionPath as InsertionPathMsg

    return InsertionPathMsg(
        times=[float(t) for t in path.times],
        positions=[Point(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in path.positions],
        z_axes=[Vector3(x=float(v[0]), y=float(v[1]), z=float(v[2])) for v in path.zaxes],
        forces=[] if path.forces is None else [
            Vector3(x=float(f[0]), y=float(f[1]), z=float(f[2])) for f in path.forces],
        reached_base=bool(reached_base), max_push=float(max_push),
        search_time=float(search_time))


def insertion_path_from_msg(msg) -> InsertionPath | None:
    """The path of a packitin_msgs/InsertionPath, None when it has no points. Raises ValueError
    for lengths that disagree or times that do not increase."""
    n = len(msg.times)
    if n == 0 and not msg.positions and not msg.z_axes:
        return None
    if len(msg.positions) != n or len(msg.z_axes) != n or len(msg.forces) not in (0, n):
        raise ValueError(f"the insertion path has {n} times, {len(msg.positions)} positions, "
                         f"{len(msg.z_axes)} z axes and {len(msg.forces)} forces: they must be "
                         f"as many (no forces: none known)")
    forces = (np.array([[f.x, f.y, f.z] for f in msg.forces], float).reshape(n, 3)
              if len(msg.forces) else None)
    return InsertionPath(np.asarray(msg.times, float),
                         np.array([[q.x, q.y, q.z] for q in msg.positions], float).reshape(n, 3),
                         np.array([[v.x, v.y, v.z] for v in msg.z_axes], float).reshape(n, 3),
                         forces)
