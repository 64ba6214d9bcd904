"""Scripted pushing episodes on the ROS-free emulator, for the estimator's tests and benchmark.

An episode: a generated scene in the emulator (the hardware's suction pump and physics), the
emulated OptiTrack (ray-cast occlusion by the robot and the held object), and a scripted joint
trajectory that lowers the held object into the container and pushes it sideways through the
objects, then lifts it. `PushingEpisode.run` steps the emulator at its 1 kHz and hands the
caller the measurements at the hardware node's rates (joint states 500 Hz, mocap 120 Hz), as the
hardware node would publish them, plus a tick at a chosen rate with the ground truth.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import mujoco
import numpy as np

from packitin_core import panda
from packitin_core.catalogue import Catalogue, load_catalogue
from packitin_core.footprint import object_aabb
from packitin_core.scene import PlacedObject, Scene
from packitin_core.world import Mismatch, World, WorldOptions
from packitin_sim.emulator import ControllerConfig, Emulator, Rate
from packitin_sim.mocap import MocapBodyReading, MocapSystem, default_camera_positions


def tip_ik(world: World, target: np.ndarray, q_init: np.ndarray, iterations: int = 200,
           tolerance: float = 1e-5) -> np.ndarray:
    """Joint positions that put the pump tip at `target` with the tool pointing straight down
    (its HOME orientation), by damped least squares from q_init, within the joint limits."""
    m = world.model
    d = mujoco.MjData(m)
    d.qpos[:] = world.home_qpos
    mujoco.mj_kinematics(m, d)
    site = world.tip_site
    rot_target = d.site_xmat[site].reshape(3, 3).copy()
    q = np.array(q_init, dtype=float)
    jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    for _ in range(iterations):
        d.qpos[world.arm_qpos] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        rot = d.site_xmat[site].reshape(3, 3)
        e_pos = target - d.site_xpos[site]
        e_rot = 0.5 * sum(np.cross(rot[:, k], rot_target[:, k]) for k in range(3))
        error = np.concatenate([e_pos, e_rot])
        if np.linalg.norm(error) < tolerance:
            break
        mujoco.mj_jacSite(m, d, jacp, jacr, site)
        jac = np.vstack([jacp[:, world.arm_dof], jacr[:, world.arm_dof]])
        step = jac.T @ np.linalg.solve(jac @ jac.T + 1e-4 * np.eye(6), error)
        q = np.clip(q + step, panda.JOINT_LOWER + 1e-3, panda.JOINT_UPPER - 1e-3)
    return q


def push_path(scene: Scene, rng: np.random.Generator,
              candidates: int = 200) -> list[tuple[float, np.ndarray]]:
    """(time, tip position) waypoints: over the container, down into it, a sideways push
    through an object, up.

    The start is among the lowest-clearance spots of `candidates` random ones (the container
    has no free spot for the held object: that is how scenes are generated), the held object
    goes down to 5 mm above what is under it there, then moves to the centre of a
    random one of the objects that stand taller than its bottom.
    """
    container = scene.container
    held = scene.object_to_pack_spec
    hx, hy = held.half_extents[:2]
    boxes = [object_aabb(scene, placed) for placed in scene.placed_objects]
    # The held object's footprint stays 1 cm off the walls (container frame, floor at z = 0).
    lim = np.array([0.5 * container.width - hx - 0.01, 0.5 * container.length - hy - 0.01])

    def top_under(lo_xy, hi_xy) -> float:
        tops = [hi[2] for lo, hi in boxes
                if np.all(lo[:2] < hi_xy - 0.002) and np.all(hi[:2] > lo_xy + 0.002)]
        return max(tops, default=0.0)

    inner = np.array([0.5 * container.width, 0.5 * container.length])

    def targets(start, bottom, room):
        """Centres of objects taller than bottom + 3 cm that can give way by `room`."""
        found = []
        for lo, hi in boxes:
            centre = 0.5 * (lo[:2] + hi[:2])
            away = centre - start
            distance = float(np.linalg.norm(away))
            if hi[2] <= bottom + 0.03 or not 0.04 < distance < 0.2:
                continue
            shift = room * away / distance
            if np.all(lo[:2] + shift > -inner) and np.all(hi[:2] + shift < inner):
                found.append(np.clip(centre, -lim, lim))
        return found

    starts = rng.uniform(-lim, lim, size=(candidates, 2))
    clearance = np.array([top_under(p - [hx, hy], p + [hx, hy]) for p in starts])
    lowest = np.argsort(clearance, kind="stable")[:max(1, candidates // 3)]
    rng.shuffle(lowest)
    start, bottom, end = starts[lowest[0]], max(clearance[lowest[0]] + 0.005, 0.01), None
    for room in (0.015, 0.0):
        for pick in lowest:
            found = targets(starts[pick], max(clearance[pick] + 0.005, 0.01), room)
            if found:
                start, bottom = starts[pick], max(clearance[pick] + 0.005, 0.01)
                end = found[int(rng.integers(len(found)))]
                break
        if end is not None:
            break
    if end is None:
        end = start
    low = bottom + held.height        # the tip is on the held object's top face
    high = container.wall_height + held.height + 0.06
    local = [(0.0, [*start, high]), (1.0, [*start, high]), (2.5, [*start, low]),
             (4.5, [*end, low]), (5.5, [*end, high]), (6.0, [*end, high])]
    return [(t, container.container_to_world(np.array(p))) for t, p in local]


def joint_trajectory(world: World, path: list[tuple[float, np.ndarray]], step: float = 0.05,
                     approach: float = 1.5) -> list[dict]:
    """Trajectory points (emulator.validate format): from HOME to the path's start in
    `approach` s, then the path sampled every `step` s (linear in tip position), by IK."""
    points = [dict(time=0.0, positions=world.home_qpos[world.arm_qpos].tolist())]
    q = world.home_qpos[world.arm_qpos].copy()
    times = np.array([t for t, _ in path])
    positions = np.array([p for _, p in path])
    q = tip_ik(world, positions[0], q)
    points.append(dict(time=approach, positions=q.tolist()))
    for s in np.arange(step, times[-1] + 1e-9, step):
        target = np.array([np.interp(s, times, positions[:, k]) for k in range(3)])
        q = tip_ik(world, target, q)
        points.append(dict(time=approach + float(s), positions=q.tolist()))
    # Velocities of the piecewise-linear path (central differences), so the PD does not lag.
    times = np.array([p["time"] for p in points])
    q_all = np.array([p["positions"] for p in points])
    qd = np.gradient(q_all, times, axis=0)
    qd[0] = qd[-1] = 0.0
    for point, v in zip(points, qd, strict=True):
        point["velocities"] = v.tolist()
    return points


@dataclass
class Tick:
    time: float
    truth: dict[str, tuple[np.ndarray, np.ndarray]]  # name -> (pos, quat) at this time


class PushingEpisode:
    """One scripted push in a scene on the emulator, with the emulated mocap."""

    def __init__(self, scene: Scene, seed: int = 0, cameras: np.ndarray | None = None,
                 mismatch: bool = False, position_noise: float = 0.0,
                 rotation_noise: float = 0.0, path: list | None = None):
        rng = np.random.default_rng(seed)
        self.scene = scene
        options = WorldOptions(mismatch=Mismatch(seed=seed) if mismatch else None)
        self.world = World(scene, options)
        # One trajectory for the whole episode: no command timeout.
        self.emulator = Emulator(self.world, ControllerConfig(command_timeout=math.inf))
        self.path = path if path is not None else push_path(scene, rng)
        points = joint_trajectory(self.world, self.path)
        self.duration = points[-1]["time"] + 0.5
        self.emulator.command(self.emulator.validate(list(panda.JOINT_NAMES), points, 0.0))
        if cameras is None:
            cameras = default_camera_positions(np.asarray(scene.container.pos))
        w = self.world
        self.tracked = [*w.object_names, w.held_name]
        self.mocap = MocapSystem(w.model, self.tracked, [*w.robot_body_names, w.held_name],
                                 np.asarray(cameras, dtype=float).reshape(-1, 3), position_noise,
                                 rotation_noise, occlusion=True, seed=seed)

    def truth(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        d, m = self.world.data, self.world.model
        return {n: (d.xpos[m.body(n).id].copy(), d.xquat[m.body(n).id].copy())
                for n in self.tracked}

    def run(self, on_joint_state: Callable[[float, np.ndarray, np.ndarray], None],
            on_mocap: Callable[[float, list[MocapBodyReading]], None],
            on_tick: Callable[[Tick], None], tick_rate: float,
            joint_rate: float = 500.0, mocap_rate: float = 120.0,
            duration: float | None = None) -> None:
        """Step the emulator to the end of the episode; at each rate, hand over what the
        hardware node would publish (joint states, mocap frames) and then the tick."""
        e = self.emulator
        rates = Rate(joint_rate), Rate(mocap_rate), Rate(tick_rate)
        end = self.duration if duration is None else duration
        while e.time < end:
            e.step()
            t = e.time
            if rates[0].due(t):
                q, qd, _ = e.joint_state()
                on_joint_state(t, q, qd)
            if rates[1].due(t):
                on_mocap(t, self.mocap.read(self.world.data))
            if rates[2].due(t):
                on_tick(Tick(t, self.truth()))


def standing_scene(objects: dict[str, tuple[float, float]], scene_id: str = "hand_built",
                   catalogue: Catalogue | None = None) -> Scene:
    """The catalogue's container and object to pack, with the named catalogue objects standing
    upright at (x, y) in the world (for hand-made test situations)."""
    catalogue = catalogue or load_catalogue()
    floor = catalogue.container.pos[2]
    specs = {catalogue.object_to_pack.name: catalogue.object_to_pack}
    placed = []
    for name, (x, y) in objects.items():
        spec = catalogue.get(name)
        specs[name] = spec
        placed.append(PlacedObject(name, (x, y, floor + 0.5 * spec.height), (1.0, 0.0, 0.0, 0.0)))
    return Scene(scene_id=scene_id, seed=None, container=catalogue.container, object_specs=specs,
                 object_to_pack=catalogue.object_to_pack.name, placed_objects=placed)
