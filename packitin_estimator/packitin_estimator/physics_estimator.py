"""Physics-based object tracking under occlusion, free of ROS.

The estimator keeps a MuJoCo copy of the scene (the nominal world model: rigid pump, nominal
masses and frictions, no joint friction) and advances it to the time of the latest input:

* The arm is driven kinematically from the measured joint states, interpolated to each physics
  step (extrapolated with the last velocity for at most `max_extrapolation`, then held): every
  step its qpos is set to q(t_k) and its qvel to (q(t_k+1) - q(t_k)) / dt, so that it ends the
  step where it was measured to be and pushes what it touches with the measured velocity. Its
  joints get a large armature (`arm_armature`) and no damping in this model, so contact impulses
  barely slow it within a step: it acts as a kinematic pusher of (nearly) infinite inertia.
* An object that the mocap sees (a valid measurement no older than `lost_timeout`, and no newer
  frame saying it is lost) is OBSERVED: its estimate is the latest measurement. In the model it
  is set to the measured pose with the velocity of a least-squares fit over `velocity_window`.
  Slower than `rest_speed`, it is at rest: zero velocity, and the model holds the mean of its
  measurements as long as they stay within `rest_deadband` / `rest_angle_deadband` of it.
  (Set to every noisy pose with finite-difference velocities, observed objects jostled their
  hidden neighbours by millimetres with 0.3 mm of mocap noise.)
* An object it does not see is PREDICTED: MuJoCo integrates it from its last known state under
  the contacts with the arm, the held object, the container and the other objects, as long as
  something disturbs it: it touches the robot, the attached held object, an observed object
  that moves (or was just re-acquired), or a hidden object that is still moving after such a
  contact (`settle_time`), directly or through other hidden objects. Hidden objects that
  nothing disturbs keep their pose: integrated from poses a little off the true ones (mocap
  noise, a model that differs from the world), resting stacks would otherwise settle into the
  model's own equilibrium and creep.
* The held object is a child body of the pump nozzle: it follows the tip while attached. When
  the pump lets go (`set_held_attached(False)`), its collisions are switched off and its
  estimate is the last mocap measurement (the rigid model cannot let it fall).

Re-acquisition: when a predicted object is seen again, its pose is set kinematically to the
measurement (no motion through the objects between the two poses) with zero velocity. Its
predicted and measured poses may differ; if the measurement overlaps a neighbour that was
predicted wrongly, MuJoCo's contact pushes the neighbour out at a speed of roughly depth / time
constant (the model's 0.02 s: a 2 cm overlap threw a standing can at 0.25 m/s, 3 cm at
0.45 m/s and 1 cm past touching). For `reacquire_blend` s after re-acquisition the re-acquired
object's contacts therefore get a soft time constant that stiffens geometrically from
`reacquire_timeconst` back to the model's own (through geom_solref, made to dominate the pair
with a large geom_solmix), so the overlap is resolved by a push that grows only as fast as
needed to overcome friction (0.1 m/s for the 2 cm case, 0.15 m/s for 3 cm, no overshoot);
and every predicted object's speed is capped (`max_linear_speed`, `max_angular_speed`) after
each update as a safety net. The observed objects are not affected: they are set to their
measurements anyway.

Bad input raises InputError (the caller logs it and carries on; the estimate is unchanged):
unknown body names, NaN/inf, quaternions that are zero or off unit length by more than
`quaternion_tolerance` (those within it are normalised), stamps older than the latest of that
stream (equal stamps are duplicates, ignored without error), joint vectors of the wrong size.

Deterministic: the same inputs in the same order give the same estimates (one MjData, no
threads).
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from dataclasses import dataclass

import mujoco
import numpy as np

from packitin_core.poses import PoseError, check_pose
from packitin_core.scene import Scene
from packitin_core.world import World, WorldOptions

OBSERVED, PREDICTED = "observed", "predicted"


class InputError(ValueError):
    """A measurement that the estimator refuses; `reason` is a short key for rate-limiting."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


@dataclass(frozen=True)
class EstimatorConfig:
    timestep: float = 0.002            # s, the model's physics step
    lost_timeout: float = 0.1          # s without a fresh valid measurement: the body is lost
    max_extrapolation: float = 0.05    # s the arm may be extrapolated past its last joint state
    max_gap: float = 0.5               # s; a longer jump in time is not integrated (see update)
    velocity_window: float = 0.1       # s of measurements an observed object's velocity fits
    quaternion_tolerance: float = 0.01  # | |q| - 1 | beyond which a quaternion is refused
    reacquire_blend: float = 0.5       # s of soft contacts for an object just seen again
    reacquire_timeconst: float = 0.2   # s, their contact time constant (MuJoCo solref)
    rest_speed: float = 0.02           # m/s; slower observed objects are at rest (velocity 0)
    rest_deadband: float = 0.001       # m an object at rest may seem to move (mocap noise)
    rest_angle_deadband: float = 0.01  # rad, the same for its orientation
    settle_time: float = 0.3           # s a hidden object stays simulated after a disturbance
    max_linear_speed: float = 1.0      # m/s, cap on predicted objects
    max_angular_speed: float = 20.0    # rad/s, cap on predicted objects
    arm_armature: float = 50.0         # kg m^2 on each arm joint: the arm is a kinematic pusher
    joint_history: float = 1.0         # s of joint states kept for interpolation

    def __post_init__(self):
        positive = ("timestep", "lost_timeout", "max_gap", "velocity_window",
                    "quaternion_tolerance", "reacquire_timeconst", "max_linear_speed",
                    "max_angular_speed", "joint_history")
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"EstimatorConfig.{name} must be positive and finite, "
                                 f"got {value!r}")
        for name in ("max_extrapolation", "reacquire_blend", "arm_armature", "rest_speed",
                     "rest_deadband", "rest_angle_deadband", "settle_time"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"EstimatorConfig.{name} must be >= 0 and finite, got {value!r}")


@dataclass
class ObjectEstimate:
    name: str
    pos: np.ndarray          # (3,) m, world frame
    quat: np.ndarray         # (4,) w, x, y, z
    linear: np.ndarray       # (3,) m/s, world frame, of the body's origin
    angular: np.ndarray      # (3,) rad/s, world frame
    source: str              # OBSERVED or PREDICTED
    time_since_seen: float   # s since the last valid measurement; inf if never seen

    @property
    def observed(self) -> bool:
        return self.source == OBSERVED


class _Track:
    """Measurements of one body: its latest valid ones (for a velocity) and its lost flag."""

    def __init__(self, name: str):
        self.name = name
        self.history: deque = deque()   # (t, pos, quat) of the current run of sightings
        self.last_valid_time = -math.inf
        self.last_frame_time = -math.inf
        self.lost_flag = False           # a frame newer than the last valid one said invalid
        self.observed = False            # as of the last update
        self.blend_until = -math.inf     # soft contacts until this time (after re-acquisition)
        self.anchor = None               # (pos, quat) the model holds while it is at rest
        self.anchor_sum = None           # [sum of positions, of quaternions, count] at rest
        self.anchor_time = -math.inf     # stamp of the last measurement in the anchor
        self.velocity = (np.zeros(3), np.zeros(3))  # (linear world, angular body) if observed
        self.moving = False              # observed and faster than rest_speed
        self.frozen = None               # qpos (7) of a hidden object left undisturbed
        self.disturbed_until = -math.inf  # hidden and simulated until then

    @property
    def last(self):
        return self.history[-1] if self.history else None


class PhysicsEstimator:
    """Object states from mocap when seen, from physics when hidden. See the module text."""

    def __init__(self, scene: Scene, config: EstimatorConfig | None = None):
        self.config = config or EstimatorConfig()
        c = self.config
        self.scene = scene
        self.world = World(scene, WorldOptions(held_mode="rigid", timestep=c.timestep,
                                               joint_friction=False))
        w, m = self.world, self.world.model
        self.model, self.data = m, w.data
        m.dof_armature[w.arm_dof] = c.arm_armature + m.dof_armature[w.arm_dof]
        m.dof_damping[w.arm_dof] = 0.0
        self.dt = float(m.opt.timestep)
        self.object_names = list(w.object_names)
        self.held_name = w.held_name
        self.names = [*self.object_names, *([self.held_name] if self.held_name else [])]
        self._index = {n: i for i, n in enumerate(self.names)}
        self._tracks = [_Track(n) for n in self.names]
        self._geoms = [np.flatnonzero(m.geom_bodyid == m.body(n).id) for n in self.names]
        self._default_solref = m.geom_solref.copy()
        self._default_solmix = m.geom_solmix.copy()
        self._default_contype = m.geom_contype.copy()
        self._default_conaffinity = m.geom_conaffinity.copy()
        self._blending: set[int] = set()
        # Ratio of each body's own contact time constant to the soft one: the blend goes from
        # the soft one to its own geometrically.
        own = np.array([self._default_solref[g, 0].min() for g in self._geoms])
        self._stiffening = np.minimum(own / c.reacquire_timeconst, 1.0)
        self.held_attached = self.held_name is not None
        # Joint states: times, positions, velocities (None: not measured).
        self._joint_t: list[float] = []
        self._joint_q: list[np.ndarray] = []
        self._joint_qd: list[np.ndarray | None] = []
        self.time = 0.0                 # model time
        self.data_time = -math.inf      # latest stamp of any accepted input
        self.inputs_taken = 0           # accepted inputs: new ones can share the latest stamp
        self.steps = 0                  # physics steps taken, for cost accounting
        self._robot_body = np.zeros(m.nbody, dtype=bool)
        self._robot_body[[m.body(n).id for n in w.robot_body_names]] = True
        mujoco.mj_forward(m, self.data)
        for i in range(len(self.object_names)):  # never seen: the scene's pose, at rest
            qadr = int(w.object_qpos[i])
            self._tracks[i].frozen = self.data.qpos[qadr:qadr + 7].copy()
        self._velocity = np.zeros(6)
        self._estimates = self._read_estimates(self.time)

    # ---- inputs ------------------------------------------------------------------------------
    def add_joint_state(self, stamp: float, positions, velocities=None) -> bool:
        """A measured joint state (7 positions in panda_joint1..7 order; velocities optional).
        Returns False for a duplicate stamp; raises InputError for bad input."""
        stamp = _finite_stamp(stamp)
        q = np.asarray(positions, dtype=float).reshape(-1)
        if q.shape != (7,):
            raise InputError("joint_size", f"expected 7 joint positions, got {q.size}")
        if not np.all(np.isfinite(q)):
            raise InputError("joint_nan", "joint positions contain NaN or inf")
        qd = None
        if velocities is not None and len(velocities) > 0:
            qd = np.asarray(velocities, dtype=float).reshape(-1)
            if qd.shape != (7,):
                raise InputError("joint_size", f"expected 7 joint velocities, got {qd.size}")
            if not np.all(np.isfinite(qd)):
                raise InputError("joint_nan", "joint velocities contain NaN or inf")
        if self._joint_t:
            latest = self._joint_t[-1]
            if stamp == latest:
                return False
            if stamp < latest:
                raise InputError("joint_out_of_order", f"joint state stamped {stamp:.6f} s is "
                                 f"older than the latest one ({latest:.6f} s)")
        self._joint_t.append(stamp)
        self._joint_q.append(q.copy())
        self._joint_qd.append(qd)
        horizon = stamp - self.config.joint_history
        drop = bisect.bisect_left(self._joint_t, horizon) - 1  # keep one sample before horizon
        if drop > 0:
            del self._joint_t[:drop], self._joint_q[:drop], self._joint_qd[:drop]
        self._taken(stamp)
        return True

    def add_measurement(self, stamp: float, name: str, pos=None, quat=None,
                        valid: bool = True) -> bool:
        """A mocap reading of one body; with valid=False the pose is ignored (the body is lost).
        Returns False for a duplicate stamp; raises InputError for bad input."""
        stamp = _finite_stamp(stamp)
        index = self._index.get(name)
        if index is None:
            raise InputError("unknown_body", f"unknown body {name!r} (tracked: {self.names})")
        track = self._tracks[index]
        if stamp < track.last_frame_time:
            raise InputError("mocap_out_of_order", f"{name}: frame stamped {stamp:.6f} s is "
                             f"older than the latest one ({track.last_frame_time:.6f} s)")
        if not valid:
            if stamp > track.last_valid_time:
                track.lost_flag = True
            track.last_frame_time = stamp
            self._taken(stamp)
            return True
        pos, quat = _checked_pose(name, pos, quat, self.config.quaternion_tolerance)
        if stamp == track.last_valid_time:
            return False
        # A gap longer than the timeout ends the run of sightings: no velocity across it.
        if track.history and stamp - track.history[-1][0] > self.config.lost_timeout:
            track.history.clear()
        track.history.append((stamp, pos, quat))
        while len(track.history) > 2 and stamp - track.history[1][0] >= \
                self.config.velocity_window:
            track.history.popleft()
        track.last_valid_time = track.last_frame_time = stamp
        track.lost_flag = False
        self._taken(stamp)
        return True

    def _taken(self, stamp: float) -> None:
        self.data_time = max(self.data_time, stamp)
        self.inputs_taken += 1

    def set_held_attached(self, attached: bool) -> None:
        """Whether the pump holds the held object. Detached, it no longer collides in the
        model (a rigid child of the nozzle cannot fall) and is estimated from the mocap only."""
        if self.held_name is None or attached == self.held_attached:
            return
        self.held_attached = bool(attached)
        geoms = self._geoms[self._index[self.held_name]]
        m = self.model
        if attached:
            m.geom_contype[geoms] = self._default_contype[geoms]
            m.geom_conaffinity[geoms] = self._default_conaffinity[geoms]
        else:
            m.geom_contype[geoms] = 0
            m.geom_conaffinity[geoms] = 0

    # ---- the estimate ------------------------------------------------------------------------
    def update(self, t: float | None = None) -> list[ObjectEstimate]:
        """Advance the model to time t (default: the latest input stamp) and return the
        estimates. Physics runs in whole steps up to t; a jump of more than max_gap (a pause,
        a restart of the inputs) is not integrated: the arm and the observed objects are set
        and the predicted ones stay where they were. t earlier than the model time changes
        nothing but the observed/predicted states."""
        if t is None:
            t = self.data_time
        if not math.isfinite(t):
            return self._estimates
        c, m, d, w = self.config, self.model, self.data, self.world
        if t - self.time > c.max_gap:
            self.time = t
        else:
            steps = int(math.floor((t - self.time) / self.dt + 1e-6))
            q0 = self.arm_position(self.time)
            for _ in range(steps):
                q1 = self.arm_position(self.time + self.dt)
                d.qpos[w.arm_qpos] = q0
                d.qvel[w.arm_dof] = (q1 - q0) / self.dt
                mujoco.mj_step(m, d)
                self.time += self.dt
                q0 = q1
            self.steps += steps
            self._freeze_undisturbed(t)
        self._apply_measurements(t)
        d.qpos[w.arm_qpos] = self.arm_position(self.time)
        d.qvel[w.arm_dof] = self.arm_velocity(self.time)
        mujoco.mj_forward(m, d)
        self._estimates = self._read_estimates(t)
        return self._estimates

    @property
    def estimates(self) -> list[ObjectEstimate]:
        """The estimates of the last update."""
        return self._estimates

    def arm_position(self, t: float) -> np.ndarray:
        """Measured arm joints interpolated to t; HOME before the first joint state."""
        times = self._joint_t
        if not times:
            return self.world.home_qpos[self.world.arm_qpos]
        if t >= times[-1]:
            dt = min(t - times[-1], self.config.max_extrapolation)
            return self._joint_q[-1] + self._last_joint_velocity() * dt if dt > 0 \
                else self._joint_q[-1]
        if t <= times[0]:
            return self._joint_q[0]
        i = bisect.bisect_right(times, t) - 1
        a = (t - times[i]) / (times[i + 1] - times[i])
        return (1.0 - a) * self._joint_q[i] + a * self._joint_q[i + 1]

    def arm_velocity(self, t: float) -> np.ndarray:
        times = self._joint_t
        if not times or t >= times[-1] + self.config.max_extrapolation or t < times[0]:
            return np.zeros(7)
        if t >= times[-1]:
            return self._last_joint_velocity()
        i = bisect.bisect_right(times, t) - 1
        return (self._joint_q[i + 1] - self._joint_q[i]) / (times[i + 1] - times[i])

    def _last_joint_velocity(self) -> np.ndarray:
        if self._joint_qd[-1] is not None:
            return self._joint_qd[-1]
        if len(self._joint_t) < 2:
            return np.zeros(7)
        return (self._joint_q[-1] - self._joint_q[-2]) / (self._joint_t[-1] - self._joint_t[-2])

    def _apply_measurements(self, t: float) -> None:
        c, d, w = self.config, self.data, self.world
        for i, track in enumerate(self._tracks):
            last = track.last
            seen = (last is not None and not track.lost_flag
                    and t - track.last_valid_time <= c.lost_timeout)
            reacquired = seen and not track.observed
            track.observed = seen
            if i in self._blending:
                if t >= track.blend_until or not seen:
                    self._set_soft(i, None)
                else:  # stiffen geometrically from the soft time constant to the default
                    s = 1.0 - (track.blend_until - t) / c.reacquire_blend
                    self._set_soft(i, c.reacquire_timeconst * self._stiffening[i] ** s)
            track.velocity = _velocity_of(track.history) if seen else (np.zeros(3), np.zeros(3))
            if i >= len(self.object_names):
                continue  # the held object is a rigid child: it follows the tip
            qadr, vadr = int(w.object_qpos[i]), int(w.object_dof[i])
            if not seen:
                track.moving = False
                if track.frozen is None:  # just lost: at rest where it was last measured
                    if track.anchor is not None:
                        d.qpos[qadr:qadr + 3] = track.anchor[0]
                        d.qpos[qadr + 3:qadr + 7] = track.anchor[1]
                        d.qvel[vadr:vadr + 6] = 0.0
                    track.frozen = d.qpos[qadr:qadr + 7].copy()
                continue
            track.frozen, track.disturbed_until = None, -math.inf
            _, pos, quat = last
            linear, angular_local = track.velocity
            moving = not reacquired and float(np.linalg.norm(linear)) > c.rest_speed
            # At rest, the model holds the mean of the measurements while they stay within the
            # noise deadband of it: noisy poses would otherwise jostle the neighbours.
            if reacquired or moving or track.anchor is None or _deviates(
                    track.anchor, pos, quat, c.rest_deadband, c.rest_angle_deadband):
                track.anchor = (pos, quat)
                track.anchor_sum = [pos.copy(), quat.copy(), 1]
            elif track.anchor_time != track.last_valid_time:
                total = track.anchor_sum
                total[0] += pos
                total[1] += quat if float(quat @ total[1]) >= 0 else -quat
                total[2] += 1
                track.anchor = (total[0] / total[2], total[1] / np.linalg.norm(total[1]))
            track.anchor_time = track.last_valid_time
            d.qpos[qadr:qadr + 3] = track.anchor[0]
            d.qpos[qadr + 3:qadr + 7] = track.anchor[1]
            track.moving = moving
            if moving:
                d.qvel[vadr:vadr + 3] = linear
                d.qvel[vadr + 3:vadr + 6] = angular_local
            else:
                d.qvel[vadr:vadr + 6] = 0.0
            if reacquired and c.reacquire_blend > 0:
                track.blend_until = t + c.reacquire_blend
                self._set_soft(i, c.reacquire_timeconst)
        # Cap the predicted objects' speeds (a safety net against violent contact resolution).
        for i in range(len(self.object_names)):
            if self._tracks[i].observed:
                continue
            vadr = int(w.object_dof[i])
            _clip_norm(d.qvel[vadr:vadr + 3], c.max_linear_speed)
            _clip_norm(d.qvel[vadr + 3:vadr + 6], c.max_angular_speed)

    def _freeze_undisturbed(self, t: float) -> None:
        """Hidden objects that nothing disturbs keep their pose: integrating them from poses
        a little off (mocap noise, model error) lets stacks creep and roll by millimetres.

        Disturbers: the robot (and the held object, attached), observed objects that move or
        were just seen again (reacquire_blend), and hidden objects in their settle window that
        still move. A hidden object touching a
        disturber, or still moving in its window, stays simulated for settle_time more; this
        update, everything in contact with an active body through hidden objects is simulated
        (a stack on a pushed object moves with it); the rest go back to their frozen pose."""
        c, m, d, w = self.config, self.model, self.data, self.world
        n = len(self.object_names)
        hidden = [i for i in range(n) if not self._tracks[i].observed]
        if not hidden:
            return
        bodies = w.object_bodies
        strong = self._robot_body.copy()
        if self.held_name:
            strong[w.held_body] = self.held_attached
        speed = {}
        for i in range(n):
            track = self._tracks[i]
            if track.observed:  # moving, or just seen again (its overlaps resolve softly)
                strong[bodies[i]] = track.moving or track.blend_until > t
                continue
            vadr = int(w.object_dof[i])
            speed[i] = float(np.linalg.norm(d.qvel[vadr:vadr + 3]))
            if track.disturbed_until > t and speed[i] > c.rest_speed:
                strong[bodies[i]] = True
        ncon = d.ncon
        b1 = m.geom_bodyid[d.contact.geom1[:ncon]]
        b2 = m.geom_bodyid[d.contact.geom2[:ncon]]
        touched = np.zeros(m.nbody, dtype=bool)
        touched[b1[strong[b2]]] = True
        touched[b2[strong[b1]]] = True
        active = strong.copy()
        for i in hidden:
            if touched[bodies[i]] or strong[bodies[i]]:
                self._tracks[i].disturbed_until = t + c.settle_time
            if self._tracks[i].disturbed_until > t:
                active[bodies[i]] = True
        passable = np.zeros(m.nbody, dtype=bool)
        passable[bodies[hidden]] = True
        while True:  # spread through contacts among hidden objects
            spread = (active[b1] & passable[b2] & ~active[b2])
            spread_back = (active[b2] & passable[b1] & ~active[b1])
            if not (spread.any() or spread_back.any()):
                break
            active[b2[spread]] = True
            active[b1[spread_back]] = True
        for i in hidden:
            track = self._tracks[i]
            qadr, vadr = int(w.object_qpos[i]), int(w.object_dof[i])
            if active[bodies[i]]:
                track.frozen = d.qpos[qadr:qadr + 7].copy()
            elif track.frozen is not None:
                d.qpos[qadr:qadr + 7] = track.frozen
                d.qvel[vadr:vadr + 6] = 0.0

    def _set_soft(self, index: int, timeconst: float | None) -> None:
        """Contacts of a body with this solref time constant (None: the model's own)."""
        geoms, m = self._geoms[index], self.model
        if timeconst is not None:
            m.geom_solref[geoms, 0] = timeconst
            m.geom_solref[geoms, 1] = 1.0
            m.geom_solmix[geoms] = 1e6  # its solref dominates every contact it has
            self._blending.add(index)
        else:
            m.geom_solref[geoms] = self._default_solref[geoms]
            m.geom_solmix[geoms] = self._default_solmix[geoms]
            self._blending.discard(index)

    def _read_estimates(self, t: float) -> list[ObjectEstimate]:
        m, d = self.model, self.data
        out = []
        for i, track in enumerate(self._tracks):
            since = max(0.0, t - track.last_valid_time) if track.last is not None else math.inf
            held = i >= len(self.object_names)
            if track.observed or (held and not self.held_attached and track.last is not None):
                _, pos, quat = track.last
                linear, angular_local = track.velocity
                angular = _rotate(quat, angular_local)
                source = OBSERVED if track.observed else PREDICTED
                out.append(ObjectEstimate(track.name, pos.copy(), quat.copy(), linear, angular,
                                          source, since))
                continue
            body = int(self.world.object_bodies[i]) if not held else self.world.held_body
            mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, body, self._velocity, 0)
            out.append(ObjectEstimate(track.name, d.xpos[body].copy(), d.xquat[body].copy(),
                                      self._velocity[3:].copy(), self._velocity[:3].copy(),
                                      PREDICTED, since))
        return out


# ---- helpers -----------------------------------------------------------------------------------
def _finite_stamp(stamp) -> float:
    stamp = float(stamp)
    if not math.isfinite(stamp):
        raise InputError("bad_stamp", f"stamp {stamp!r} is not finite")
    return stamp


def _checked_pose(name: str, pos, quat, tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    try:
        return check_pose(name, pos, quat, tolerance)
    except PoseError as error:
        raise InputError(error.reason, str(error)) from None


def _velocity_of(history) -> tuple[np.ndarray, np.ndarray]:
    """(linear world, angular in the body frame) of a run of measurements: the least-squares
    slope of the positions, the rotation from the oldest to the newest orientation; zero with
    one measurement."""
    if len(history) < 2:
        return np.zeros(3), np.zeros(3)
    t0, _, q0 = history[0]
    t1, _, q1 = history[-1]
    if t1 - t0 <= 0:
        return np.zeros(3), np.zeros(3)
    times = np.array([h[0] for h in history])
    positions = np.array([h[1] for h in history])
    times -= times.mean()
    linear = times @ (positions - positions.mean(axis=0)) / float(times @ times)
    angular = np.zeros(3)
    mujoco.mju_subQuat(angular, q1, q0)  # q1 = q0 * exp(angular): in q0's frame
    # In q1's frame (a free joint's angular velocity is in the body frame).
    angular = _rotate_inverse(q1, _rotate(q0, angular))
    return linear, angular / (t1 - t0)


def _deviates(anchor, pos, quat, distance: float, angle: float) -> bool:
    """Whether (pos, quat) is more than distance / angle away from the anchor pose."""
    if float(np.linalg.norm(pos - anchor[0])) > distance:
        return True
    dot = min(1.0, abs(float(np.dot(quat, anchor[1]))))
    return 2.0 * math.acos(dot) > angle


def _rotate(quat: np.ndarray, vector: np.ndarray) -> np.ndarray:
    out = np.zeros(3)
    mujoco.mju_rotVecQuat(out, vector, quat)
    return out


def _rotate_inverse(quat: np.ndarray, vector: np.ndarray) -> np.ndarray:
    inverse = np.zeros(4)
    mujoco.mju_negQuat(inverse, quat)
    return _rotate(inverse, vector)


def _clip_norm(vector: np.ndarray, limit: float) -> None:
    norm = float(np.linalg.norm(vector))
    if norm > limit:
        vector *= limit / norm
