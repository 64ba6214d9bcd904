"""Insertion search: how the held object can get down to its pack pose through contact. ROS-free.

The placement planner says where the object should end up; this module finds how to get it
there when the way down is blocked. The object to pack hangs from a tool (the suction tool's
nozzle and housing above it, as on the arm) that a force-limited 6-DoF drive moves: three
slides and three hinges about the tip (yaw, then tilts about the object's own x and y), each a
position servo whose force (torque) is capped, and gravity compensated as the arm compensates
it. A motion is a few knots of the tip's pose (offsets from the pack pose) linearly
interpolated over time; each candidate is one rollout of the whole insertion in MuJoCo
(`mujoco.rollout`, batched and threaded), and cross-entropy search over the knots keeps the
rollouts whose object ends lowest, nearest its pack pose, upright, with the least disturbance.

Why a drive and not the arm: a rollout of the carton alone costs a tenth of one with the arm,
and the force cap is what makes a rollout mean something (a stiff drive reaches the floor
every time by forcing through objects at hundreds of newtons). What it finds is a path of the
object's pose that the MPC's INSERT can then follow with the arm (`InsertionMotion.object_zaxes`
and `object_positions` over `times`: `InsertionMotion.path()`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import mujoco
import mujoco.rollout
import numpy as np

from packitin_core import panda
from packitin_core.paths import InsertionPath
from packitin_core.scene import Scene, build_scene_spec

Pose = tuple[Sequence[float], Sequence[float]]  # (pos xyz, quat wxyz), world frame

DRIVE_BODY = "insertion_tool"
# Drive joints, in this order: the tip's world x, y, z, then yaw about world z and the object's
# tilts about its own x and y axes (after the yaw), all about the tip.
DRIVE_JOINTS = ("drive_x", "drive_y", "drive_z", "drive_yaw", "drive_tilt_x", "drive_tilt_y")
N_DRIVE = len(DRIVE_JOINTS)


@dataclass(frozen=True)
class InsertionSettings:
    """The drive, the motion's shape and the search's budget."""

    timestep: float = 0.004               # s of physics per step
    duration: float = 3.0                 # s from the first knot to the last
    hold: float = 0.6                     # s more at the last knot before scoring
    knots: int = 5                        # knots after the start (evenly spaced in time)
    # The drive: stiffness and force caps per axis. The caps bound what the arm would push
    # with (the realistic profile stops the robot at 40 N); the stiffness makes it a servo.
    force_limit: float = 25.0             # N per translation axis
    torque_limit: float = 2.0             # Nm per rotation axis (about the tip)
    stiffness: float = 3000.0             # N/m
    angular_stiffness: float = 40.0       # Nm/rad
    damping_ratio: float = 1.0
    arm_mass: float = 2.0                 # kg of reflected arm inertia on each slide
    arm_inertia: float = 0.02             # kg m^2 on each hinge
    # Where the motion starts: the tip this far above its pack height (the MPC's pre-pack
    # clearance), over the pack pose.
    clearance: float = 0.12
    # The search: cross-entropy over the knots.
    samples: int = 96                     # rollouts per iteration
    iterations: int = 6
    elites: int = 10
    # Initial spread of each knot's offset: x and y (m), z (m), yaw (rad), tilts (rad).
    spread: tuple[float, float, float, float, float] = (0.02, 0.03, 0.15, 0.35, 0.35)
    max_offset: float = 0.06              # m, knots' x-y offsets are clipped to this
    max_tilt: float = 0.7                 # rad, per tilt axis
    push_depth: float = 0.02              # m the last knot's mean is below the pack height
    # Scoring (per rollout, of its final state): m of height above the pack pose, m of x-y
    # distance, rad of tilt, and what the other objects were moved (the placement planner's
    # weighted displacement).
    w_height: float = 100.0
    w_xy: float = 10.0
    w_tilt: float = 2.0
    w_disturbance: float = 1.0
    displacement_weights: tuple[float, float, float] = (1.0, 1.0, 10.0)
    w_escape: float = 10.0                # per object pushed out of the container
    # What counts as having reached the base (the MPC's INSERT end): the object's centre
    # within base_tolerance of the pack height, upright within base_tilt.
    base_tolerance: float = 0.015
    base_tilt: float = 0.15
    xy_tolerance: float = 0.03
    threads: int = 2
    seed: int = 0

    def __post_init__(self) -> None:
        positive = ("timestep", "duration", "force_limit", "torque_limit", "stiffness",
                    "angular_stiffness", "damping_ratio", "arm_mass", "arm_inertia")
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be finite and > 0, got {value!r}")
        for name in ("knots", "samples", "iterations", "elites"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        if self.elites > self.samples:
            raise ValueError(f"elites ({self.elites}) must not exceed samples ({self.samples})")

    @property
    def steps(self) -> int:
        return int(round((self.duration + self.hold) / self.timestep))


@dataclass
class InsertionMotion:
    """The best motion found. Poses are world frame, quat wxyz; times in s from its start."""

    knots: np.ndarray              # (knots + 1, 6) tip targets: x, y, z, yaw, tilt_x, tilt_y
    knot_times: np.ndarray         # (knots + 1,)
    times: np.ndarray              # (n,) of the simulated path below
    object_positions: np.ndarray   # (n, 3) the held object's centre as simulated
    object_quats: np.ndarray       # (n, 4)
    object_zaxes: np.ndarray       # (n, 3)
    drive_forces: np.ndarray       # (n, 3) N, world: the drive's push on the tool (gravity
    #                                compensated), what the arm must add to carry it so
    cost: float
    reached_base: bool
    height_above_pack: float       # m, at the end
    xy_error: float                # m, at the end
    tilt: float                    # rad, at the end
    disturbance: float             # weighted displacement of the other objects
    max_push: float                # N, largest drive force of the path (translation, norm)
    final_poses: dict[str, tuple[np.ndarray, np.ndarray]]  # the other objects, at the end
    rollouts: int
    search_time: float             # s, wall clock
    history: list[dict] = field(default_factory=list)  # per iteration: best and elite costs
    # The straight descent (the first candidate): how far down it got, whether it reached.
    straight_descent: dict = field(default_factory=dict)

    def path(self, every: int = 1) -> InsertionPath:
        """The held object's path, one point in `every` steps (and the last)."""
        index = np.unique(np.append(np.arange(0, len(self.times), every), len(self.times) - 1))
        return InsertionPath(self.times[index], self.object_positions[index],
                             self.object_zaxes[index], self.drive_forces[index])

    def target_at(self, t: float) -> np.ndarray:
        """The tip's target (x, y, z, yaw, tilt_x, tilt_y) at time t (held at the ends)."""
        return interpolate_knots(self.knots, self.knot_times, np.array([t]))[0]


def interpolate_knots(knots: np.ndarray, knot_times: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Piecewise-linear targets (len(t), 6) through the knots, held before and after."""
    return np.column_stack([np.interp(t, knot_times, knots[:, k]) for k in range(N_DRIVE)])


def drive_rotation(yaw: np.ndarray, tilt_x: np.ndarray, tilt_y: np.ndarray) -> np.ndarray:
    """(n, 3, 3) rotations Rz(yaw) Rx(tilt_x) Ry(tilt_y): the drive's hinges in order."""
    cz, sz = np.cos(yaw), np.sin(yaw)
    cx, sx = np.cos(tilt_x), np.sin(tilt_x)
    cy, sy = np.cos(tilt_y), np.sin(tilt_y)
    n = np.broadcast(yaw, tilt_x, tilt_y).shape
    rz = np.zeros(n + (3, 3))
    rz[..., 0, 0], rz[..., 0, 1], rz[..., 1, 0], rz[..., 1, 1], rz[..., 2, 2] = cz, -sz, sz, cz, 1
    rx = np.zeros(n + (3, 3))
    rx[..., 0, 0], rx[..., 1, 1], rx[..., 1, 2], rx[..., 2, 1], rx[..., 2, 2] = 1, cx, -sx, sx, cx
    ry = np.zeros(n + (3, 3))
    ry[..., 0, 0], ry[..., 0, 2], ry[..., 1, 1], ry[..., 2, 0], ry[..., 2, 2] = cy, sy, 1, -sy, cy
    return rz @ rx @ ry


def _yaw_of(quat: Sequence[float]) -> float:
    w, x, y, z = (float(v) for v in quat)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


class InsertionSearch:
    """Cross-entropy search of insertion motions in one scene. Build once, search per goal.
    Not thread-safe; close() stops the rollout threads."""

    def __init__(self, scene: Scene, settings: InsertionSettings | None = None):
        self.settings = settings or InsertionSettings()
        self.scene = scene
        self.object_spec = scene.object_to_pack_spec
        if self.object_spec.shape != "box":
            raise ValueError("the insertion search models a box object to pack")
        self.placed_names = list(scene.object_names)
        self.model = self._build_model()
        m = self.model
        self._nstate = mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        offset = mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_TIME)
        self._drive_qpos = np.array([offset + m.joint(j).qposadr[0] for j in DRIVE_JOINTS])
        self._object_qpos = np.array([offset + m.joint(f"{n}_joint").qposadr[0]
                                      for n in self.placed_names], dtype=int)
        self._threads = int(self.settings.threads)
        self._rollout = mujoco.rollout.Rollout(nthread=self._threads)
        self._thread_data = [mujoco.MjData(m) for _ in range(max(1, self._threads))]
        self._data = mujoco.MjData(m)
        self.half_height = 0.5 * float(self.object_spec.height)

    def close(self) -> None:
        self._rollout.close()

    def __enter__(self) -> InsertionSearch:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- model -------------------------------------------------------------------------------
    def _build_model(self) -> mujoco.MjModel:
        s = self.settings
        spec = build_scene_spec(self.scene, timestep=s.timestep, include_ground=False)
        tool = spec.worldbody.add_body(name=DRIVE_BODY, pos=[0.0, 0.0, 0.0])
        tool.gravcomp = 1.0  # the arm carries the tool and the object's weight
        for name, kind, axis in zip(
                DRIVE_JOINTS, ["slide"] * 3 + ["hinge"] * 3,
                ([1, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, 1], [1, 0, 0], [0, 1, 0]),
                strict=True):
            joint = tool.add_joint(name=name, axis=axis, type=(
                mujoco.mjtJoint.mjJNT_SLIDE if kind == "slide" else mujoco.mjtJoint.mjJNT_HINGE))
            joint.armature = s.arm_mass if kind == "slide" else s.arm_inertia
        obj = self.object_spec
        half = obj.half_extents
        tool.add_geom(name="insertion_object", type=mujoco.mjtGeom.mjGEOM_BOX,
                      size=list(half), pos=[0.0, 0.0, -half[2]], mass=obj.mass,
                      friction=[obj.friction, 0.005, 0.0001], condim=4, rgba=list(obj.rgba))
        nozzle = panda.PUMP_NOZZLE_LENGTH
        tool.add_geom(name="insertion_nozzle", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                      size=[panda.PUMP_NOZZLE_RADIUS, 0.5 * nozzle, 0.0], pos=[0, 0, 0.5 * nozzle],
                      mass=0.0, condim=4, rgba=[0.1, 0.1, 0.1, 1])
        tool.add_geom(name="insertion_housing", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                      size=[panda.PUMP_HOUSING_RADIUS, 0.5 * panda.PUMP_HOUSING_LENGTH, 0.0],
                      pos=[0, 0, nozzle + 0.5 * panda.PUMP_HOUSING_LENGTH], mass=0.3, condim=4,
                      rgba=[0.3, 0.3, 0.3, 1])
        for k, name in enumerate(DRIVE_JOINTS):
            linear = k < 3
            kp = s.stiffness if linear else s.angular_stiffness
            inertia = (s.arm_mass + obj.mass) if linear else s.arm_inertia
            kv = 2.0 * s.damping_ratio * math.sqrt(kp * inertia)
            limit = s.force_limit if linear else s.torque_limit
            act = spec.add_actuator(name=f"{name}_servo", target=name,
                                    trntype=mujoco.mjtTrn.mjTRN_JOINT)
            act.gaintype = mujoco.mjtGain.mjGAIN_FIXED
            act.biastype = mujoco.mjtBias.mjBIAS_AFFINE
            act.gainprm[0] = kp
            act.biasprm[:3] = [0.0, -kp, -kv]
            act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
            act.forcerange = [-limit, limit]
            spec.add_sensor(name=f"{name}_force", type=mujoco.mjtSensor.mjSENS_ACTUATORFRC,
                            objtype=mujoco.mjtObj.mjOBJ_ACTUATOR, objname=f"{name}_servo")
        model = spec.compile()
        model.opt.jacobian = mujoco.mjtJacobian.mjJAC_SPARSE
        return model

    # ---- geometry ----------------------------------------------------------------------------
    def object_pose_from_drive(self, drive: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The held object's centre (n, 3) and z axis (n, 3) from drive coordinates (n, 6)."""
        drive = np.atleast_2d(drive)
        rotation = drive_rotation(drive[:, 3], drive[:, 4], drive[:, 5])
        centre = drive[:, :3] - self.half_height * rotation[:, :, 2]
        return centre, rotation[:, :, 2]

    def pack_drive(self, pack_pos: np.ndarray, pack_quat: np.ndarray) -> np.ndarray:
        """Drive coordinates of the object upright at its pack pose."""
        tip = np.asarray(pack_pos, float) + np.array([0.0, 0.0, self.half_height])
        return np.array([*tip, _yaw_of(pack_quat), 0.0, 0.0])

    # ---- simulation --------------------------------------------------------------------------
    def start_state(self, object_poses: Mapping[str, Pose] | None,
                    drive: np.ndarray) -> np.ndarray:
        """FULLPHYSICS state: the objects at the given poses (default: the scene's), the tool
        at drive coordinates `drive`, all at rest."""
        m, d = self.model, self._data
        mujoco.mj_resetData(m, d)
        for name in self.placed_names:
            pos, quat = (object_poses or {}).get(name) or (self.scene.placed(name).pos,
                                                            self.scene.placed(name).quat)
            adr = m.joint(f"{name}_joint").qposadr[0]
            d.qpos[adr:adr + 3] = pos
            d.qpos[adr + 3:adr + 7] = quat
        for k, name in enumerate(DRIVE_JOINTS):
            d.qpos[m.joint(name).qposadr[0]] = drive[k]
        state = np.empty(self._nstate)
        mujoco.mj_getState(m, d, state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        return state

    def rollouts(self, start: np.ndarray, knots: np.ndarray,
                 knot_times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Simulate each candidate (k, knots, 6) from `start`: states (k, steps, nstate) and
        sensor data (k, steps, nsensor)."""
        s = self.settings
        steps = s.steps
        t = (np.arange(steps) + 1) * s.timestep
        controls = np.stack([interpolate_knots(c, knot_times, t) for c in knots])
        count = len(knots)
        initial = np.tile(start, (count, 1))
        states, sensors = self._rollout.rollout(
            [self.model] * count, self._thread_data, initial, controls,
            initial_warmstart=np.zeros((count, self.model.nv)))
        return states, sensors

    # ---- scoring -----------------------------------------------------------------------------
    def score(self, start: np.ndarray, states: np.ndarray, sensors: np.ndarray,
              pack_pos: np.ndarray) -> dict[str, np.ndarray]:
        """Per rollout: cost and its parts, from the final state."""
        s = self.settings
        final = states[:, -1]
        centre, zaxis = self.object_pose_from_drive(final[:, self._drive_qpos])
        height = centre[:, 2] - pack_pos[2]
        xy = np.linalg.norm(centre[:, :2] - pack_pos[:2], axis=1)
        tilt = np.arccos(np.clip(zaxis[:, 2], -1.0, 1.0))
        weights = np.asarray(s.displacement_weights)
        starts = start[self._object_qpos[:, None] + np.arange(3)]          # (n, 3)
        ends = final[:, self._object_qpos[:, None] + np.arange(3)]         # (k, n, 3)
        moved = np.linalg.norm((ends - starts[None]) * weights, axis=2)    # (k, n)
        disturbance = moved.sum(axis=1)
        container = self.scene.container
        local = container.world_to_container(ends.reshape(-1, 3)).reshape(ends.shape)
        half = 0.5 * np.array(container.size[:2])
        escaped = (np.any(np.abs(local[..., :2]) > half + 0.01, axis=2)
                   | (local[..., 2] > container.h_max)).sum(axis=1)
        finite = np.all(np.isfinite(final), axis=1)
        cost = (s.w_height * np.maximum(0.0, height) + s.w_xy * xy + s.w_tilt * tilt
                + s.w_disturbance * disturbance + s.w_escape * escaped)
        cost = np.where(finite, cost, np.inf)
        reached = (finite & (height < s.base_tolerance) & (tilt < s.base_tilt)
                   & (xy < s.xy_tolerance))
        force = np.linalg.norm(sensors[:, :, :3], axis=2).max(axis=1)
        return dict(cost=cost, height=height, xy=xy, tilt=tilt, disturbance=disturbance,
                    escaped=escaped, reached=reached, max_push=force)

    def replay(self, object_poses: Mapping[str, Pose] | None, knots: np.ndarray,
               knot_times: np.ndarray, pack_pos: Sequence[float]) -> dict[str, float]:
        """One motion's outcome in this model (its own timestep and options): the score's
        parts, as plain numbers. knots (knots + 1, 6) start with the start pose."""
        knots = np.asarray(knots, float)
        start = self.start_state(object_poses, knots[0])
        states, sensors = self.rollouts(start, knots[None], np.asarray(knot_times, float))
        parts = self.score(start, states, sensors, np.asarray(pack_pos, float))
        return {k: (bool(v[0]) if v.dtype == bool else float(v[0])) for k, v in parts.items()}

    # ---- search ------------------------------------------------------------------------------
    def search(self, object_poses: Mapping[str, Pose] | None, pack_pos: Sequence[float],
               pack_quat: Sequence[float], seed: int | None = None,
               start_drive: np.ndarray | None = None) -> InsertionMotion:
        """The best motion from the tool over the pack pose (or `start_drive`) down to it."""
        wall = time.perf_counter()
        s = self.settings
        rng = np.random.default_rng(s.seed if seed is None else seed)
        pack_pos = np.asarray(pack_pos, float)
        goal = self.pack_drive(pack_pos, np.asarray(pack_quat, float))
        start_drive = (goal + np.array([0, 0, s.clearance, 0, 0, 0]) if start_drive is None
                       else np.asarray(start_drive, float))
        start = self.start_state(object_poses, start_drive)
        knot_times = np.linspace(0.0, s.duration, s.knots + 1)
        # Mean: a straight descent from the start to push_depth below the pack pose.
        fraction = knot_times[1:] / s.duration
        mean = np.zeros((s.knots, N_DRIVE))
        mean[:, :3] = (start_drive[:3] + fraction[:, None] * (goal[:3] - start_drive[:3]))
        mean[:, 2] -= s.push_depth * fraction
        mean[:, 3] = goal[3]
        mean[:, 4:] = 0.0
        xy, z, yaw, tilt_x, tilt_y = s.spread
        std = np.tile(np.array([xy, xy, z, yaw, tilt_x, tilt_y]), (s.knots, 1))
        std[-1, :2] *= 0.5  # the end is near the pack pose
        low = np.concatenate([goal[:2] - s.max_offset, [goal[2] - 0.05, goal[3] - 1.0,
                                                         -s.max_tilt, -s.max_tilt]])
        high = np.concatenate([goal[:2] + s.max_offset, [start_drive[2] + 0.02, goal[3] + 1.0,
                                                          s.max_tilt, s.max_tilt]])
        best = None
        history = []
        for iteration in range(s.iterations):
            candidates = mean[None] + std[None] * rng.standard_normal((s.samples, *mean.shape))
            if iteration == 0:
                candidates[0] = mean  # the straight descent is always tried
            if best is not None:
                candidates[1] = best[0][1:]  # and the best so far again (noise-free)
            candidates = np.clip(candidates, low, high)
            full = np.concatenate([np.tile(start_drive, (s.samples, 1, 1)), candidates], axis=1)
            states, sensors = self.rollouts(start, full, knot_times)
            scores = self.score(start, states, sensors, pack_pos)
            order = np.argsort(scores["cost"])
            top = order[0]
            if iteration == 0:
                straight = {k: (bool(v[0]) if v.dtype == bool else float(v[0]))
                            for k, v in scores.items()}
            if best is None or scores["cost"][top] < best[1]:
                best = (full[top].copy(), float(scores["cost"][top]), states[top].copy(),
                        {k: v[top] for k, v in scores.items()}, sensors[top, :, :3].copy())
            elite = candidates[order[:s.elites]]
            mean = elite.mean(axis=0)
            std = np.maximum(elite.std(axis=0), 0.1 * np.array(
                [xy, xy, z, yaw, tilt_x, tilt_y])[None])
            history.append({"iteration": iteration, "best": float(scores["cost"][top]),
                            "elite_mean": float(np.mean(scores["cost"][order[:s.elites]])),
                            "reached": int(scores["reached"].sum())})
        knots, cost, path, parts, forces = best
        drive = path[:, self._drive_qpos]
        centre, _ = self.object_pose_from_drive(drive)
        quats = np.zeros((len(drive), 4))
        rotation = drive_rotation(drive[:, 3], drive[:, 4], drive[:, 5])
        for i, r in enumerate(rotation):
            mujoco.mju_mat2Quat(quats[i], r.reshape(-1))
        final = path[-1]
        poses = {name: (final[adr:adr + 3].copy(), final[adr + 3:adr + 7].copy())
                 for name, adr in zip(self.placed_names, self._object_qpos, strict=True)}
        return InsertionMotion(
            knots=knots, knot_times=knot_times,
            times=(np.arange(len(drive)) + 1) * s.timestep, object_positions=centre,
            object_quats=quats, object_zaxes=rotation[:, :, 2].copy(), drive_forces=forces,
            cost=cost, reached_base=bool(parts["reached"]),
            height_above_pack=float(parts["height"]), xy_error=float(parts["xy"]),
            tilt=float(parts["tilt"]), disturbance=float(parts["disturbance"]),
            max_push=float(parts["max_push"]), final_poses=poses,
            rollouts=s.samples * s.iterations, search_time=time.perf_counter() - wall,
            history=history, straight_descent=straight)
