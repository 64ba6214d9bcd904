"""Packing scenes: what is in the container and where, saved as YAML, built as a MuJoCo spec.

ROS-free. `generate_scene` fills the container the way the paper's experiments did: drop the
distractors in, shake the container, let them settle, and keep the scene only when everything
ended inside and the free space is reduced: by default the object to pack fits somewhere on the
floor, but nowhere with room to spare (GeneratorSettings.free_space), so that a careless placement
collides and a good one needs precision or a push; or, for the harder "none" variant, it has no
collision-free placement at all.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import yaml

from packitin_sim.catalogue import (
    Catalogue,
    Container,
    ObjectSpec,
    add_container,
    add_object,
    load_catalogue,
)
from packitin_sim.panda import TOOL_CLEARANCE_RADIUS

SCENE_FORMAT = "packitin_scene/1"
DEFAULT_TIMESTEP = 0.002
# Friction model. With MuJoCo's defaults (pyramidal cones, impratio 1) resting objects creep
# through their friction cones (soft friction): settled scenes drifted 2-18 mm in 2 s, and
# piles kept sliding at 0.006 s steps. Elliptic cones with impratio 10 hold them to a fraction
# of a millimetre at 0.002 s and 0.006 s steps alike.
DEFAULT_CONE = mujoco.mjtCone.mjCONE_ELLIPTIC
DEFAULT_IMPRATIO = 10.0


# --------------------------------------------------------------------------------------------
# Scene data


@dataclass(frozen=True)
class PlacedObject:
    """An object at a pose in the world frame; quat is (w, x, y, z)."""

    name: str
    pos: tuple[float, float, float]
    quat: tuple[float, float, float, float]


@dataclass
class Scene:
    """A container, its contents and the object to pack. Self-contained: it carries the specs."""

    scene_id: str
    seed: int | None  # generator seed; None for a hand-built scene
    container: Container
    object_specs: dict[str, ObjectSpec]  # the object to pack and every placed object, by name
    object_to_pack: str
    placed_objects: list[PlacedObject]
    # Free-form provenance, saved with the scene: the generator's attempt and rejections.
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        names = [placed.name for placed in self.placed_objects]
        if len(set(names)) != len(names):
            raise ValueError(f"scene {self.scene_id}: placed object names repeat: {names}")
        missing = [n for n in [self.object_to_pack, *names] if n not in self.object_specs]
        if missing:
            raise ValueError(f"scene {self.scene_id}: no object spec for {missing}")

    @property
    def object_to_pack_spec(self) -> ObjectSpec:
        return self.object_specs[self.object_to_pack]

    @property
    def object_names(self) -> list[str]:
        """Names of the placed objects, in order."""
        return [placed.name for placed in self.placed_objects]

    def spec(self, name: str) -> ObjectSpec:
        return self.object_specs[name]

    def placed(self, name: str) -> PlacedObject:
        for placed in self.placed_objects:
            if placed.name == name:
                return placed
        raise KeyError(f"scene {self.scene_id}: no placed object {name!r}; has {self.object_names}")

    def to_dict(self) -> dict:
        return {
            "format": SCENE_FORMAT,
            "scene_id": self.scene_id,
            "seed": self.seed,
            "info": _plain(self.info),
            "container": self.container.to_dict(),
            "object_to_pack": self.object_to_pack_spec.to_dict(),
            "objects": [
                {
                    **self.object_specs[placed.name].to_dict(),
                    "pos": [float(p) for p in placed.pos],
                    "quat": [float(q) for q in placed.quat],
                }
                for placed in self.placed_objects
            ],
        }

    @classmethod
    def from_dict(cls, data: Any, source: str = "<memory>") -> Scene:
        if not isinstance(data, dict) or data.get("format") != SCENE_FORMAT:
            raise ValueError(f"{source}: not a scene file (expected format: {SCENE_FORMAT})")
        missing = [key for key in ("scene_id", "container", "object_to_pack") if key not in data]
        if missing:
            raise ValueError(f"{source}: missing key(s) {missing}")
        object_to_pack = ObjectSpec.from_dict(data["object_to_pack"], f"{source}: object_to_pack")
        specs = {object_to_pack.name: object_to_pack}
        placed_objects = []
        for index, entry in enumerate(data.get("objects") or []):
            where = f"{source}: objects[{index}]"
            if not isinstance(entry, dict) or "pos" not in entry or "quat" not in entry:
                raise ValueError(f"{where}: each object needs pos and quat, got {entry!r}")
            pose_keys = ("pos", "quat")
            spec = ObjectSpec.from_dict(
                {k: v for k, v in entry.items() if k not in pose_keys}, where
            )
            specs[spec.name] = spec
            placed_objects.append(
                PlacedObject(
                    spec.name, _floats(entry["pos"], 3, where), _floats(entry["quat"], 4, where)
                )
            )
        seed = data.get("seed")
        return cls(
            scene_id=str(data["scene_id"]),
            seed=None if seed is None else int(seed),
            container=Container.from_dict(data["container"], f"{source}: container"),
            object_specs=specs,
            object_to_pack=object_to_pack.name,
            placed_objects=placed_objects,
            info=dict(data.get("info") or {}),
        )

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        header = (
            f"# PackItIn scene {self.scene_id}. Poses: world frame, quat (w, x, y, z); metres.\n"
        )
        body = yaml.dump(self.to_dict(), Dumper=_SceneDumper, sort_keys=False, width=100)
        path.write_text(header + body)
        return path

    @classmethod
    def load(cls, path: str | Path) -> Scene:
        path = Path(path)
        return cls.from_dict(yaml.safe_load(path.read_text()), source=str(path))


class _SceneDumper(yaml.SafeDumper):
    """Writes lists of numbers on one line ([x, y, z]) and everything else in block style."""


def _represent_list(dumper: yaml.SafeDumper, data: list) -> yaml.Node:
    flow = all(isinstance(item, (int, float, str, bool)) for item in data)
    return dumper.represent_sequence("tag:yaml.org,2002:seq", data, flow_style=flow)


_SceneDumper.add_representer(list, _represent_list)


def _plain(value: Any) -> Any:
    """Convert numpy scalars/arrays and tuples to plain YAML-safe Python values."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def _floats(values: Any, length: int, where: str) -> tuple:
    if not isinstance(values, (list, tuple)) or len(values) != length:
        raise ValueError(f"{where}: expected {length} numbers, got {values!r}")
    return tuple(float(v) for v in values)


# --------------------------------------------------------------------------------------------
# MuJoCo


def build_scene_spec(
    scene: Scene,
    include_objects: bool = True,
    timestep: float = DEFAULT_TIMESTEP,
    include_ground: bool = True,
    cone: mujoco.mjtCone = DEFAULT_CONE,
    impratio: float = DEFAULT_IMPRATIO,
) -> mujoco.MjSpec:
    """A MjSpec with the container and (optionally) the placed objects as free bodies.

    The placed poses become the model's qpos0, so mj_resetData gives the scene. No robot and no
    object to pack: other modules add those. The ground plane 'ground' is the z = 0 plane the
    robot base stands on. cone, impratio: see DEFAULT_CONE.
    """
    spec = mujoco.MjSpec()
    spec.modelname = scene.scene_id
    spec.option.timestep = timestep
    spec.option.cone = cone
    spec.option.impratio = impratio
    if include_ground:
        spec.worldbody.add_geom(
            name="ground",
            type=mujoco.mjtGeom.mjGEOM_PLANE,
            size=[0.0, 0.0, 0.05],
            rgba=[0.8, 0.8, 0.8, 1.0],
        )
    spec.worldbody.add_light(name="top_light", pos=[0.5, 0.0, 2.0], dir=[0.0, 0.0, -1.0],
                             diffuse=[0.45, 0.45, 0.45])
    add_container(spec, scene.container)
    if include_objects:
        for placed in scene.placed_objects:
            add_object(spec, scene.spec(placed.name), placed.name, placed.pos, placed.quat)
    return spec


def object_poses(
    model: mujoco.MjModel, data: mujoco.MjData, names: Iterable[str]
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """World pose (pos, quat wxyz) of each named body, as copies.

    Free bodies are read from qpos (exact after mj_step); other bodies from xpos/xquat, which
    are only as fresh as the last mj_kinematics/mj_forward.
    """
    poses = {}
    for name in names:
        body_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
        if body_id < 0:
            raise KeyError(f"no body named {name!r} in the model")
        joint_id = model.body_jntadr[body_id]
        if joint_id >= 0 and model.jnt_type[joint_id] == mujoco.mjtJoint.mjJNT_FREE:
            adr = model.jnt_qposadr[joint_id]
            poses[name] = (data.qpos[adr : adr + 3].copy(), data.qpos[adr + 3 : adr + 7].copy())
        else:
            poses[name] = (data.xpos[body_id].copy(), data.xquat[body_id].copy())
    return poses


# --------------------------------------------------------------------------------------------
# Geometry in the container frame (x along the width, y along the length, z up from the floor)

# Cylinders become inscribed prisms: an under-approximation, so a collision found with it is a
# real collision (radial error r (1 - cos(pi / 32)) = 0.2 mm at r = 4 cm).
CYLINDER_SIDES = 32


def _rotation(quat: Sequence[float]) -> np.ndarray:
    matrix = np.zeros(9)
    mujoco.mju_quat2Mat(matrix, np.asarray(quat, dtype=float))
    return matrix.reshape(3, 3)


def _local_vertices(obj: ObjectSpec) -> np.ndarray:
    if obj.shape == "box":
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        return signs * obj.half_extents
    angles = 2.0 * np.pi * np.arange(CYLINDER_SIDES) / CYLINDER_SIDES
    ring = obj.radius * np.column_stack([np.cos(angles), np.sin(angles)])
    half_height = 0.5 * obj.height
    return np.vstack(
        [np.column_stack([ring, np.full(len(ring), z)]) for z in (-half_height, half_height)]
    )


def object_vertices(scene: Scene, placed: PlacedObject) -> np.ndarray:
    """Vertices (container frame) of the object's convex polytope (cylinder: inscribed prism)."""
    world = _local_vertices(scene.spec(placed.name)) @ _rotation(placed.quat).T + placed.pos
    return scene.container.world_to_container(world)


def object_aabb(scene: Scene, placed: PlacedObject) -> tuple[np.ndarray, np.ndarray]:
    """Exact axis-aligned bounds (container frame) of the true object (cylinders exact too)."""
    obj = scene.spec(placed.name)
    rotation = scene.container.rotation.T @ _rotation(placed.quat)  # object -> container
    centre = scene.container.world_to_container(np.asarray(placed.pos))
    if obj.shape == "box":
        half = np.abs(rotation) @ obj.half_extents
    else:
        axis = rotation[:, 2]
        half = np.abs(axis) * 0.5 * obj.height + obj.radius * np.sqrt(
            np.clip(1.0 - axis**2, 0.0, 1.0)
        )
    return centre - half, centre + half


def _convex_hull_2d(points: np.ndarray) -> np.ndarray:
    """Counter-clockwise convex hull (Andrew's monotone chain); collinear points dropped."""
    points = np.unique(np.round(points, 12), axis=0)  # sorted by x, then y
    if len(points) < 3:
        return points

    def cross(o, a, b) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list = []
    for point in points:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], point) <= 0.0:
            lower.pop()
        lower.append(point)
    upper: list = []
    for point in points[::-1]:
        while len(upper) >= 2 and cross(upper[-2], upper[-1], point) <= 0.0:
            upper.pop()
        upper.append(point)
    return np.array(lower[:-1] + upper[:-1])


def slab_shadow(vertices: np.ndarray, z_low: float, z_high: float) -> np.ndarray | None:
    """Shadow on the floor of (convex hull of vertices) cut to z_low <= z <= z_high.

    The cut polytope's vertices are the original vertices inside the slab plus the crossings of
    its edges with the two planes; crossings of every vertex pair contain those, and lie inside
    the polytope, so their hull is exact. Returns a CCW polygon, or None if the cut has no area.
    """
    z = vertices[:, 2]
    pieces = [vertices[(z >= z_low) & (z <= z_high), :2]]
    first, second = np.triu_indices(len(vertices), k=1)
    for plane in (z_low, z_high):
        z_a, z_b = z[first], z[second]
        crossing = (z_a - plane) * (z_b - plane) < 0.0
        t = (plane - z_a[crossing]) / (z_b[crossing] - z_a[crossing])
        a, b = vertices[first[crossing]], vertices[second[crossing]]
        pieces.append((a + t[:, None] * (b - a))[:, :2])
    points = np.vstack(pieces)
    if len(points) < 3:
        return None
    hull = _convex_hull_2d(points)
    if len(hull) < 3:
        return None
    return hull


def _placement_grid(container: Container, grid: float) -> tuple[np.ndarray, float]:
    """Grid points covering the whole floor, and the largest distance to the nearest one."""
    half_width, half_length = 0.5 * container.width, 0.5 * container.length
    nx = int(math.ceil(container.width / grid)) + 1
    ny = int(math.ceil(container.length / grid)) + 1
    xs = np.linspace(-half_width, half_width, nx)
    ys = np.linspace(-half_length, half_length, ny)
    points = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2)
    covering_radius = 0.5 * math.hypot(xs[1] - xs[0], ys[1] - ys[0])
    return points, covering_radius


def has_collision_free_placement(
    scene: Scene, grid: float = 0.0025, yaws: int = 72, certify: bool = True,
    clearance: float = 0.0, tool_radius: float = 0.0,
) -> bool:
    """Whether the object to pack fits upright on the container floor without touching anything.

    Checks the footprint rectangle against the walls and against the floor shadow of every
    placed object cut to the object's height band (separating-axis test, exact for convex
    polygons), at every point of a `grid`-spaced lattice over the floor and `yaws` yaw angles
    over [0, pi) (the footprint's symmetry).

    certify=True shrinks the footprint by the lattice's covering distance (translation plus
    rotation to the nearest sample, about 3 mm with the defaults), so that False is a
    certificate: no placement exists anywhere in the continuum, not only at the samples. True
    then means a placement exists up to that shrinkage.

    clearance: the footprint is first grown by this much on every side (m): True then means
    the object fits with at least that room all round.

    tool_radius: the footprint's centre also stays this far from every inner wall (m): where
    a tool wider than the object, reaching below the walls' top, can set it down.
    """
    shrink = (_covering_distance(scene, grid, yaws) if certify else 0.0) - clearance
    return _first_free_sample(scene, grid, yaws, shrink, tool_radius) is not None


def find_collision_free_placement(
    scene: Scene, grid: float = 0.0025, yaws: int = 72
) -> PlacedObject | None:
    """An upright pose (world frame) of the object to pack on the floor that collides with
    nothing, at a sample of the same lattice as has_collision_free_placement; None if no
    sample is free."""
    sample = _first_free_sample(scene, grid, yaws, 0.0)
    if sample is None:
        return None
    x, y, yaw = sample
    container = scene.container
    obj = scene.object_to_pack_spec
    centre = container.container_to_world(np.array([x, y, 0.5 * obj.height]))
    quat = np.zeros(4)
    mujoco.mju_mulQuat(
        quat, np.asarray(container.quat, dtype=float), _quat_from_axis_angle([0, 0, 1], yaw)
    )
    return PlacedObject(obj.name, tuple(float(c) for c in centre), tuple(float(q) for q in quat))


def _footprint_half_extents(scene: Scene) -> tuple[float, float]:
    obj = scene.object_to_pack_spec
    if obj.shape != "box":  # a cylinder's footprint needs a circle test, not written yet
        raise NotImplementedError("the placement test is implemented for a box object to pack")
    return float(obj.half_extents[0]), float(obj.half_extents[1])


def _covering_distance(scene: Scene, grid: float, yaws: int) -> float:
    """How far any footprint point can be from its place at the nearest lattice sample."""
    _, translation = _placement_grid(scene.container, grid)
    half_diagonal = math.hypot(*_footprint_half_extents(scene))
    return translation + 2.0 * half_diagonal * math.sin(0.25 * np.pi / yaws)


def _first_free_sample(
    scene: Scene, grid: float, yaws: int, shrink: float, tool_radius: float = 0.0
) -> tuple[float, float, float] | None:
    """First lattice sample (x, y, yaw in the container frame) where the footprint, shrunk by
    `shrink`, is inside the walls, its centre at least `tool_radius` from them, and overlaps no
    object's shadow; None if there is none."""
    container = scene.container
    obj = scene.object_to_pack_spec
    half_x, half_y = _footprint_half_extents(scene)
    half_x, half_y = half_x - shrink, half_y - shrink
    if half_x <= 0.0 or half_y <= 0.0:
        raise ValueError(f"grid {grid} / {yaws} yaws too coarse for the footprint of {obj.name}")
    points, _ = _placement_grid(container, grid)
    yaw_values = np.pi * np.arange(yaws) / yaws

    obstacles = []
    for placed in scene.placed_objects:
        shadow = slab_shadow(object_vertices(scene, placed), 0.0, obj.height)
        if shadow is not None:
            edges = np.roll(shadow, -1, axis=0) - shadow
            normals = np.column_stack([edges[:, 1], -edges[:, 0]])
            normals /= np.linalg.norm(normals, axis=1, keepdims=True)
            projections = shadow @ normals.T
            obstacles.append((shadow, normals, projections.min(axis=0), projections.max(axis=0)))

    for yaw in yaw_values:
        cos_yaw, sin_yaw = math.cos(yaw), math.sin(yaw)
        axis_x, axis_y = np.array([cos_yaw, sin_yaw]), np.array([-sin_yaw, cos_yaw])
        # Walls: the footprint's bounding box must stay within the inner floor (touching is free).
        reach_x = half_x * abs(cos_yaw) + half_y * abs(sin_yaw)
        reach_y = half_x * abs(sin_yaw) + half_y * abs(cos_yaw)
        free = (np.abs(points[:, 0]) <= 0.5 * container.width - max(reach_x, tool_radius)) & (
            np.abs(points[:, 1]) <= 0.5 * container.length - max(reach_y, tool_radius)
        )
        for shadow, normals, low, high in obstacles:
            if not free.any():
                break
            candidates = np.flatnonzero(free)
            centres = points[candidates]
            # Axis-aligned pre-filter, then the separating-axis test on the survivors.
            near = (
                (centres[:, 0] + reach_x > shadow[:, 0].min())
                & (centres[:, 0] - reach_x < shadow[:, 0].max())
                & (centres[:, 1] + reach_y > shadow[:, 1].min())
                & (centres[:, 1] - reach_y < shadow[:, 1].max())
            )
            candidates, centres = candidates[near], centres[near]
            overlap = np.ones(len(centres), dtype=bool)
            for axis, half in ((axis_x, half_x), (axis_y, half_y)):
                centre_on_axis = centres @ axis
                shadow_on_axis = shadow @ axis
                overlap &= (centre_on_axis + half > shadow_on_axis.min()) & (
                    centre_on_axis - half < shadow_on_axis.max()
                )
            footprint_reach = half_x * np.abs(normals @ axis_x) + half_y * np.abs(normals @ axis_y)
            centre_on_normals = centres @ normals.T
            overlap &= np.all(
                (centre_on_normals + footprint_reach > low)
                & (centre_on_normals - footprint_reach < high),
                axis=1,
            )
            free[candidates[overlap]] = False
        if free.any():
            x, y = points[np.flatnonzero(free)[0]]
            return float(x), float(y), float(yaw)
    return None


# Objects may sink this far into walls/floor (MuJoCo's soft contacts) and still count as inside.
CONTAINMENT_TOLERANCE = 0.003


def containment_violations(scene: Scene, tolerance: float = CONTAINMENT_TOLERANCE) -> list[str]:
    """Why placed objects are not inside the container (empty list: all inside).

    Inside = the object's volume within the inner walls and the floor, its top no higher than
    the rim (so stacking is allowed only while everything stays below the rim), and its centre
    below h_max (the paper's t_z < h_max).
    """
    container = scene.container
    half_width, half_length = 0.5 * container.width, 0.5 * container.length
    problems = []
    for placed in scene.placed_objects:
        low, high = object_aabb(scene, placed)
        centre_height = scene.container.world_to_container(np.asarray(placed.pos))[2]
        if low[0] < -half_width - tolerance or high[0] > half_width + tolerance:
            problems.append(f"{placed.name}: outside the walls in x ({low[0]:.3f}..{high[0]:.3f})")
        if low[1] < -half_length - tolerance or high[1] > half_length + tolerance:
            problems.append(f"{placed.name}: outside the walls in y ({low[1]:.3f}..{high[1]:.3f})")
        if low[2] < -tolerance:
            problems.append(f"{placed.name}: below the floor (bottom at {low[2]:.3f})")
        if high[2] > container.wall_height + tolerance:
            problems.append(f"{placed.name}: sticks out above the rim (top at {high[2]:.3f})")
        if centre_height >= container.h_max:
            problems.append(f"{placed.name}: centre {centre_height:.3f} not below h_max")
    return problems


# --------------------------------------------------------------------------------------------
# Generation


@dataclass(frozen=True)
class GeneratorSettings:
    """How distractors are put in, shaken and settled, and what counts as a usable scene."""

    timestep: float = DEFAULT_TIMESTEP
    # Insertion, as a person filling the crate would: one object at a time in random order, in a
    # random resting orientation, let go just above the most open of a few random spots, and left
    # to land before the next one.
    drop_gap: float = 0.01  # m, between the object's lowest point and what is under it
    drop_candidates: int = 20
    drop_tilt: float = 0.25  # rad, largest tilt away from a resting orientation
    drop_time: float = 0.4  # s per object
    # Shaking = horizontal pulses of the container's acceleration, applied as the equal and
    # opposite pseudo-force on the contents (a horizontal part of gravity, in MuJoCo terms).
    shake_pulses: tuple[int, int] = (3, 6)
    shake_pulse_duration: tuple[float, float] = (0.15, 0.3)  # s, half-sine pulses
    shake_acceleration: tuple[float, float] = (1.5, 3.5)  # m/s^2, pulse peak
    settle_time: float = 1.0  # s, after shaking
    # (timestep, duration): reloaded at rest, nothing may move more than the limits in that time
    rest_checks: tuple[tuple[float, float], ...] = ((0.002, 0.5), (0.006, 1.0))
    rest_max_displacement: float = 0.002  # m
    rest_max_rotation: float = 0.035  # rad
    max_penetration: float = 0.004  # m, deeper contacts reject the scene as not physical
    placement_grid: float = 0.0025  # m
    placement_yaws: int = 72
    # What room the object to pack finds on the floor (upright, checked on the placement grid):
    # - "reduced" (default): it fits somewhere, but nowhere with free_clearance of room on every
    #   side: the free space is reduced until a careless placement collides (the paper's
    #   "intentionally reduce the available free space"), and a good one needs precision or a
    #   push of a few millimetres;
    # - "none": no collision-free placement at all (certified for the continuum). Harder than
    #   the paper's scenes in our physics: on four such scenes not one of 1200 sampled poses let
    #   a straight, force-limited (30-60 N) descent of the carton reach the floor, not even the
    #   pose of least overlap: it lands on the flat top of what it overlaps, which a push from
    #   above cannot move (README, "Scenes");
    # - "reachable": "reduced", where the fitting place is also one the robot can set it down:
    #   its centre at least tool_radius from every wall. The pump housing is wider than the
    #   carton (40 mm radius against 31.5 mm) and reaches below the walls' top, so a carton
    #   can not go flush against a wall; a "reduced" scene whose only fitting places are there
    #   asks for a push from above as "none" does;
    # - "any": the first settled fill, whatever room it leaves (the paper's "100 random
    #   scenes"; the benchmark's default kind). free_place_flags says which room it has.
    free_space: str = "reduced"
    free_clearance: float = 0.01  # m
    tool_radius: float = TOOL_CLEARANCE_RADIUS  # m, the planner's tool_radius

    def __post_init__(self) -> None:
        if self.free_space not in FREE_SPACE_MODES:
            raise ValueError(f"free_space must be one of {FREE_SPACE_MODES}, got "
                             f"{self.free_space!r}")
        if not (math.isfinite(self.free_clearance) and self.free_clearance > 0.0):
            raise ValueError(f"free_clearance must be > 0 m, got {self.free_clearance!r}")
        if not (math.isfinite(self.tool_radius) and self.tool_radius >= 0.0):
            raise ValueError(f"tool_radius must be >= 0 m, got {self.tool_radius!r}")


FREE_SPACE_MODES = ("reduced", "reachable", "none", "any")


class SceneGenerationError(RuntimeError):
    pass


def generate_scene(
    seed: int,
    catalogue: Catalogue | None = None,
    n_objects: int = 5,
    max_attempts: int = 50,
    settings: GeneratorSettings | None = None,
) -> Scene:
    """A settled, cluttered scene of the first `n_objects` distractors, deterministic in `seed`.

    Attempt k simulates with a generator seeded by (seed, k); the first attempt whose scene has
    every object at rest and inside and the free space that settings.free_space asks for is
    returned. MuJoCo runs single-threaded here, so the result is reproducible on a given
    machine and build.
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    seed = int(seed)
    catalogue = catalogue or load_catalogue()
    settings = settings or GeneratorSettings()
    if not 1 <= n_objects <= len(catalogue.distractors):
        raise ValueError(
            f"n_objects must be in 1..{len(catalogue.distractors)} (distractors in "
            f"{catalogue.source}), got {n_objects}"
        )
    distractors = catalogue.distractors[:n_objects]
    specs = {obj.name: obj for obj in [catalogue.object_to_pack, *distractors]}
    parked = _parking_poses(catalogue.container, distractors)
    template = Scene(
        scene_id=f"scene_{seed:06d}",
        seed=seed,
        container=catalogue.container,
        object_specs=specs,
        object_to_pack=catalogue.object_to_pack.name,
        placed_objects=parked,
    )
    model = build_scene_spec(template, timestep=settings.timestep, include_ground=True).compile()
    data = mujoco.MjData(model)
    rejections: dict[str, int] = {}
    for attempt in range(max_attempts):
        rng = np.random.default_rng([seed, attempt])
        reason = _fill_container(model, data, template, rng, settings)
        poses = object_poses(model, data, template.object_names)
        scene = Scene(
            scene_id=template.scene_id,
            seed=seed,
            container=template.container,
            object_specs=specs,
            object_to_pack=template.object_to_pack,
            placed_objects=[
                PlacedObject(name, tuple(float(p) for p in pos), tuple(float(q) for q in quat))
                for name, (pos, quat) in poses.items()
            ],
            info={"generator": "insert_shake_settle", "attempt": attempt, "n_objects": n_objects,
                  "free_space": settings.free_space},
        )
        if reason is None and containment_violations(scene):
            reason = "not inside"
        if reason is None:
            reason = _free_space_rejection(scene, settings)
        if reason is None:
            scene.info["rejected_attempts"] = dict(sorted(rejections.items()))
            return scene
        rejections[reason] = rejections.get(reason, 0) + 1
    raise SceneGenerationError(
        f"seed {seed}: no usable scene in {max_attempts} attempts (rejections: {rejections})"
    )


def _free_space_rejection(scene: Scene, settings: GeneratorSettings) -> str | None:
    grid, yaws = settings.placement_grid, settings.placement_yaws
    if settings.free_space == "any":
        return None
    if settings.free_space == "none":
        return "free placement" if has_collision_free_placement(scene, grid, yaws) else None
    if not has_collision_free_placement(scene, grid, yaws, certify=False):
        return "no free placement"
    if settings.free_space == "reachable" and not has_collision_free_placement(
            scene, grid, yaws, certify=False, tool_radius=settings.tool_radius):
        return "no reachable free placement"
    if has_collision_free_placement(scene, grid, yaws, certify=False,
                                    clearance=settings.free_clearance):
        return "roomy"
    return None


def free_place_flags(scene: Scene, settings: GeneratorSettings | None = None) -> dict[str, bool]:
    """What room the object to pack finds in `scene`, on the generator's placement lattice:
    collision_free, an upright placement on the floor touching nothing exists; reachable, one
    whose centre is also tool_radius from every wall, where the tool can set it down."""
    settings = settings or GeneratorSettings()
    grid, yaws = settings.placement_grid, settings.placement_yaws
    collision_free = has_collision_free_placement(scene, grid, yaws, certify=False)
    reachable = collision_free and has_collision_free_placement(
        scene, grid, yaws, certify=False, tool_radius=settings.tool_radius)
    return {"collision_free": bool(collision_free), "reachable": bool(reachable)}


def _parking_poses(container: Container, objects: Sequence[ObjectSpec]) -> list[PlacedObject]:
    """Poses on the ground beside the container where objects wait to be put in."""
    parked = []
    for index, obj in enumerate(objects):
        local = np.array([container.width + 1.0 + 0.5 * index, 0.0, 0.0])
        world = container.container_to_world(local)
        world[2] = obj.half_extents[2]  # resting on the z = 0 ground
        parked.append(PlacedObject(obj.name, tuple(world), (1.0, 0.0, 0.0, 0.0)))
    return parked


def _quat_from_axis_angle(axis: Sequence[float], angle: float) -> np.ndarray:
    quat = np.zeros(4)
    mujoco.mju_axisAngle2Quat(quat, np.asarray(axis, dtype=float), float(angle))
    return quat


def _resting_orientation(
    obj: ObjectSpec, rng: np.random.Generator, tilt: float, max_height: float
) -> np.ndarray:
    """An orientation (container frame) resting on a random face, as a person would put the
    object in: faces that leave it taller than `max_height` (the rim) are not used, nor the
    rim of a flat tin; the others are chosen with probability proportional to their area. Then
    a random yaw and a tilt of up to `tilt` radians."""
    # (rotation axis, angle) bringing each pair of faces down, its area and the height it gives
    if obj.shape == "box":
        x, y, z = obj.size
        faces = [
            ([1, 0, 0], 0.0, x * y, z),
            ([0, 1, 0], np.pi / 2, y * z, x),
            ([1, 0, 0], np.pi / 2, x * z, y),
        ]
    else:
        radius, height = obj.size
        faces = [([1, 0, 0], 0.0, np.pi * radius**2, height)]  # on an end
        if height > 2.0 * radius:
            faces.append(([1, 0, 0], np.pi / 2, 2.0 * radius * height, 2.0 * radius))  # on its side
    usable = [face for face in faces if face[3] <= max_height] or [min(faces, key=lambda f: f[3])]
    areas = [face[2] for face in usable]
    probabilities = np.array(areas) / np.sum(areas)
    axis, angle, _, _ = usable[int(rng.choice(len(usable), p=probabilities))]
    face_down = _quat_from_axis_angle(axis, angle + np.pi * rng.integers(2))  # either side down
    yaw = _quat_from_axis_angle([0, 0, 1], rng.uniform(0.0, 2.0 * np.pi))
    tilt_axis = rng.normal(size=3)
    tilt_axis[2] = 0.0
    tilted = _quat_from_axis_angle(tilt_axis / np.linalg.norm(tilt_axis), rng.uniform(0.0, tilt))
    quat = np.zeros(4)
    mujoco.mju_mulQuat(quat, yaw, face_down)
    mujoco.mju_mulQuat(quat, tilted, quat.copy())
    return quat


def _drop_pose(
    scene: Scene,
    obj: ObjectSpec,
    occupied: list[tuple[np.ndarray, np.ndarray]],
    rng: np.random.Generator,
    settings: GeneratorSettings,
) -> tuple[np.ndarray, np.ndarray]:
    """A resting orientation over the most open of a few random spots (container frame).

    occupied: (low, high) bounds of the objects already in. A spot's openness is the gap
    between the new object's bounds and the nearest occupied bounds or wall (negative when they
    overlap). The object starts just above whatever is under it, so it never starts in contact.
    """
    container = scene.container
    floor_half = np.array([0.5 * container.width, 0.5 * container.length])
    for _ in range(100):  # an orientation whose shadow fits the floor
        quat = _resting_orientation(obj, rng, settings.drop_tilt, container.wall_height)
        half = np.abs(_rotation(quat)) @ obj.half_extents
        room = floor_half - half[:2]
        if np.all(room > 0.0):
            break
    else:
        raise SceneGenerationError(f"{obj.name} does not fit in the container")
    spots = rng.uniform(-room, room, size=(settings.drop_candidates, 2))
    openness = np.min(room - np.abs(spots), axis=1)
    for low, high in occupied:
        gaps = np.maximum(low[:2] - (spots + half[:2]), (spots - half[:2]) - high[:2])
        openness = np.minimum(openness, gaps.max(axis=1))
    best = int(np.argmax(openness))
    xy = spots[best]
    below = [
        high[2]
        for low, high in occupied
        if np.all(low[:2] < xy + half[:2]) and np.all(high[:2] > xy - half[:2])
    ]
    bottom = max([0.0, *below]) + settings.drop_gap
    return np.array([xy[0], xy[1], bottom + half[2]]), quat


def _turn_angle(obj: ObjectSpec, quat_a: np.ndarray, quat_b: np.ndarray) -> float:
    """Angle (rad) between two orientations; for a cylinder, between its axes (a spin about
    its own axis changes nothing)."""
    if obj.shape == "cylinder":
        cosine = float(np.dot(_rotation(quat_a)[:, 2], _rotation(quat_b)[:, 2]))
        return math.acos(min(1.0, max(-1.0, cosine)))
    return 2.0 * math.acos(min(1.0, abs(float(np.dot(quat_a, quat_b)))))


def _fill_container(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    scene: Scene,
    rng: np.random.Generator,
    settings: GeneratorSettings,
) -> str | None:
    """Simulate one fill of the container; return a rejection reason or None (data = result)."""
    mujoco.mj_resetData(model, data)  # also clears the warm start, so attempts do not leak
    container = scene.container
    container_quat = np.asarray(container.quat, dtype=float)
    gravity = np.array([0.0, 0.0, -9.81])
    model.opt.gravity[:] = gravity

    def steps(seconds: float) -> int:
        return max(1, int(round(seconds / settings.timestep)))

    joints = {
        placed.name: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"{placed.name}_joint")
        for placed in scene.placed_objects
    }
    inserted: list[str] = []
    for index in rng.permutation(len(scene.placed_objects)):
        placed = scene.placed_objects[index]
        obj = scene.spec(placed.name)
        occupied = [  # bounds of what is already in
            object_aabb(scene, PlacedObject(name, tuple(pos), tuple(quat)))
            for name, (pos, quat) in object_poses(model, data, inserted).items()
        ]
        centre, quat = _drop_pose(scene, obj, occupied, rng, settings)
        world_quat = np.zeros(4)
        mujoco.mju_mulQuat(world_quat, container_quat, quat)
        qpos_adr, dof_adr = (
            model.jnt_qposadr[joints[placed.name]],
            model.jnt_dofadr[joints[placed.name]],
        )
        data.qpos[qpos_adr : qpos_adr + 3] = container.container_to_world(centre)
        data.qpos[qpos_adr + 3 : qpos_adr + 7] = world_quat
        data.qvel[dof_adr : dof_adr + 6] = 0.0
        inserted.append(placed.name)
        for _ in range(steps(settings.drop_time)):
            mujoco.mj_step(model, data)

    for _ in range(int(rng.integers(settings.shake_pulses[0], settings.shake_pulses[1] + 1))):
        duration = rng.uniform(*settings.shake_pulse_duration)
        peak = rng.uniform(*settings.shake_acceleration)
        angle = rng.uniform(0.0, 2.0 * np.pi)
        direction = container.rotation @ np.array([math.cos(angle), math.sin(angle), 0.0])
        n_steps = steps(duration)
        for step in range(n_steps):
            model.opt.gravity[:] = gravity - peak * math.sin(np.pi * step / n_steps) * direction
            mujoco.mj_step(model, data)
    model.opt.gravity[:] = gravity

    for _ in range(steps(settings.settle_time)):
        mujoco.mj_step(model, data)

    # The scene is this state. Check it the way it will be used, loaded with zero velocity at
    # the simulator's and at the MPC's time step: nothing may move (a pile that holds at
    # 0.002 s can slide at 0.006 s, and a can may still be rolling).
    settled_qpos = data.qpos.copy()
    names = list(joints)
    generator_timestep = model.opt.timestep
    for timestep, duration in settings.rest_checks:
        mujoco.mj_resetData(model, data)
        data.qpos[:] = settled_qpos
        model.opt.timestep = timestep
        before = object_poses(model, data, names)
        for _ in range(max(1, int(round(duration / timestep)))):
            mujoco.mj_step(model, data)
        after = object_poses(model, data, names)
        model.opt.timestep = generator_timestep
        for name in names:
            moved = np.linalg.norm(after[name][0] - before[name][0])
            turned = _turn_angle(scene.spec(name), before[name][1], after[name][1])
            if moved > settings.rest_max_displacement or turned > settings.rest_max_rotation:
                return f"not at rest at dt {timestep}"
    mujoco.mj_resetData(model, data)
    data.qpos[:] = settled_qpos
    mujoco.mj_forward(model, data)
    if data.ncon and data.contact.dist[: data.ncon].min() < -settings.max_penetration:
        return "deep penetration"
    return None


def upright_scene(objects: Sequence[tuple[ObjectSpec, tuple[float, float]]],
                  catalogue: Catalogue | None = None, scene_id: str = "hand_built") -> Scene:
    """A hand-built scene: the catalogue's container and object to pack, with each object
    standing upright (z up) on the floor at world (x, y). For tests and examples."""
    catalogue = catalogue or load_catalogue()
    floor = catalogue.container.pos[2]
    specs = {catalogue.object_to_pack.name: catalogue.object_to_pack}
    placed = []
    for spec, (x, y) in objects:
        specs[spec.name] = spec
        placed.append(PlacedObject(spec.name, (float(x), float(y), floor + 0.5 * spec.height),
                                   (1.0, 0.0, 0.0, 0.0)))
    return Scene(scene_id=scene_id, seed=None, container=catalogue.container, object_specs=specs,
                 object_to_pack=catalogue.object_to_pack.name, placed_objects=placed)
