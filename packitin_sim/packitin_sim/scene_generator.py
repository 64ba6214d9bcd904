"""Generated scenes: the container filled the way the paper's experiments did. ROS-free.

`generate_scene` drops the distractors in, shakes the container, lets them settle, and keeps
the scene only when everything ended inside and the free space is the kind asked for
(GeneratorSettings.free_space): "reduced" (the object to pack fits somewhere on the floor, but
nowhere with room to spare), "reachable" (and the tool can set it down there), "none" (no
collision-free placement at all) or "any" (the first settled fill).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from packitin_core.catalogue import Catalogue, Container, ObjectSpec, load_catalogue
from packitin_core.footprint import (
    containment_violations,
    has_collision_free_placement,
    object_aabb,
    quat_from_axis_angle,
    rotation_matrix,
)
from packitin_core.panda import TOOL_CLEARANCE_RADIUS
from packitin_core.scene import (
    DEFAULT_TIMESTEP,
    PlacedObject,
    Scene,
    build_scene_spec,
    object_poses,
)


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
    face_down = quat_from_axis_angle(axis, angle + np.pi * rng.integers(2))  # either side down
    yaw = quat_from_axis_angle([0, 0, 1], rng.uniform(0.0, 2.0 * np.pi))
    tilt_axis = rng.normal(size=3)
    tilt_axis[2] = 0.0
    tilted = quat_from_axis_angle(tilt_axis / np.linalg.norm(tilt_axis), rng.uniform(0.0, tilt))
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
        half = np.abs(rotation_matrix(quat)) @ obj.half_extents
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
        cosine = float(np.dot(rotation_matrix(quat_a)[:, 2], rotation_matrix(quat_b)[:, 2]))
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
