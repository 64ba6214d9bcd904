"""The physics-informed placement planner (the paper's Algorithm 1, Eq. placement_cost). ROS-free.

Given the container, the current poses of the objects in it and the object to pack:
sample S upright poses of the object on the container floor, teleport it to each, integrate the
physics M steps (one batched, multi-threaded `mujoco.rollout` call for all samples), and score
each with

    J = sum_j || W * (t(T_j settled) - t(T_j)) ||_2  +  beta * K(settled)

(W * d is the elementwise weighted displacement; K = lasting penetrations, see below). The best
sample's settled pose is the answer, with G, the objects the object to pack collides with at the
sampled pose.

Choices the paper leaves open, made here:
- The sum runs over the placed objects and the object to pack. The object to pack is a free body
  (no robot holds it in the planner's model), so without its own term the cheapest way to
  resolve an overlap is to shoot it up out of the crate and leave the others in place: on a
  generated scene, the best samples of four seeds all did exactly that. Its downward
  displacement is not counted: teleported onto the floor, it sinks into its soft contact by the
  same fraction of a millimetre wherever it lands.
- The given poses are first settled in the planner's model for presettle_steps (objects at
  rest afterwards): J then measures what a sample disturbs, not the model relaxing an estimate.
- Samples: the object upright (its z along the container's z), yaw uniform, x and y uniform over
  the positions where its footprint (yaw-aware bounding box) stays within the inner walls, and
  so does the pump housing's disc if the tool reaches below the walls' top (tool_radius),
  centre at floor + height / 2. All other objects start at rest.
- K counts pairs of bodies (object-object, object-container) whose deepest contact still
  penetrates more than `penetration_threshold` after the M steps. It is measured by contact
  sensors in the planner's model (reduce="mindist") in a threaded probe rollout of one step from
  the settled states: a sensor row is computed at the state before its step, and contacts do not
  depend on the solve, so the probe does no solver iterations and gives exactly the row an
  (M + 1)-th full step would, at under half its cost. The M steps run with sensors disabled.
  Pairs, not contact points: a box resting on a box makes up to 8 contact points, and one bad
  pair must not count as eight.
- G: the placed objects with a contact of negative distance to the object to pack at the
  sampled pose (mj_fwdPosition on the pre-settled state), as in Algorithm 1 line 11.
- The pose returned is the best sample's settled x, y (kept within the samples' room) and
  yaw, upright, at floor + height / 2 (the sampled height): the MPC is asked for an upright
  object on the floor, and G was found at that height. The raw settled pose is in the result
  too. The random strategy returns its sampled pose as it is (it is simulated only so that its
  cost is known).
- No warm-start leaks between samples: every rollout starts from an explicit zero
  qacc_warmstart (a warm start left over from another sample moves results by centimetres;
  mujoco.rollout also zeroes it when none is given, but that is not promised). Thread count is
  fixed per planner (MuJoCo does not promise results across thread counts); with it,
  each sample's rollout is independent of the others and of which thread ran it.
- Physics: build_scene_spec's contact model (elliptic cones, impratio 10, condim 4; the world
  model of the emulator and the nominal models are built the same way), no ground plane, sparse
  constraint Jacobians (see _build_model). On generated scenes a step costs about 110 us on one
  core, three quarters of it in the solver; with no solver iterations at all it still costs 40 us
  (collisions, constraint set-up). Cheaper settings changed the chosen sample, on 10 generated
  scenes, sometimes to one that has lasting penetrations under these settings (the MPC's):
  MuJoCo's default contact model (pyramidal, condim 3, impratio 1) was 1.5x faster and changed
  5 choices, 2 of them to such a sample; impratio 1 was 1.3x faster (3 changed, 1 such);
  iteration caps of 4 to 6 1.2x (4 to 6 changed, 1 such). Only the solver tolerance is relaxed
  (SOLVER_TOLERANCE): it changed nothing beyond floating-point noise.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import mujoco
import mujoco.rollout
import numpy as np

from packitin_core import panda
from packitin_core.catalogue import ObjectSpec, add_object
from packitin_core.footprint import object_aabb
from packitin_core.scene import PlacedObject, Scene, build_scene_spec

from .snug_spots import snug_spots

STRATEGY_PHYSICS_INFORMED = "physics_informed"
STRATEGY_RANDOM = "random"  # the paper's Uninformed Pose baseline
STRATEGIES = (STRATEGY_PHYSICS_INFORMED, STRATEGY_RANDOM)

# Where the object to pack waits in the model's qpos0 (every rollout teleports it anyway).
_PARKING_HEIGHT = 1.0  # m above the container floor
# Where a descent starts: this far above the highest object under the footprint.
_DESCENT_START_GAP = 0.005  # m
# The descending object is this much narrower on every side: a sample flush against a wall or a
# neighbour (the sampling room allows it) touches it at zero distance, and the friction of that
# soft contact held a 15 N descent to a sixth of its speed.
_DESCENT_SIDE_CLEARANCE = 0.001  # m
# Samples per rollout job. Samples differ in cost (1.7-5.3 ms on one core), and mujoco.rollout's
# default of S / 20 per job left a thread idle for 1-3 % of a plan; with 2 the loss is 0.1 %.
ROLLOUT_CHUNK_SIZE = 2
# Newton's stopping tolerance (MuJoCo's default 1e-8): 7 % fewer instructions per plan, and on 10
# generated scenes the same choices, with costs and K within the rounding noise of a dense Jacobian.
SOLVER_TOLERANCE = 1e-5

Pose = tuple[Sequence[float], Sequence[float]]  # (pos xyz, quat wxyz), world frame


class PlanningInputError(ValueError):
    """The request or the state cannot be planned from; the message says what to fix."""


@dataclass(frozen=True)
class PlannerSettings:
    """Parameters of Algorithm 1 and Eq. placement_cost (defaults: the paper's)."""

    num_samples: int = 300  # S
    settle_steps: int = 30  # M
    weights: tuple[float, float, float] = (1.0, 1.0, 10.0)  # W = (w_x, w_y, w_z)
    beta: float = 1000.0  # weight of K, the count of lasting penetrations
    penetration_threshold: float = 0.002  # m; shallower contacts are resting contacts
    timestep: float = 0.006  # s, the MPC's model step
    # Steps that settle the given poses in the planner's model before sampling (0 = off): an
    # estimated or hand-made state is never exactly at the model's rest (objects sink into
    # their soft contacts, estimates overlap by millimetres), and J should measure what the
    # sample disturbs, not the model relaxing the state (up to 7 mm of weighted displacement
    # per plan on hand-built scenes, enough to let a touching sample beat a free one).
    presettle_steps: int = 30
    # Beyond the paper: the last refine_fraction of the S samples are drawn around the settled
    # poses of the refine_elites best of the first ones (Gaussian, refine_spread_xy m and
    # refine_spread_yaw rad), where the physics pushed the object towards room. In scenes with
    # little free space, uniform samples rarely land where the object fits; see plan().
    refine_fraction: float = 1.0 / 3.0
    refine_elites: int = 8
    refine_spread_xy: float = 0.01
    refine_spread_yaw: float = 0.15
    # Beyond the paper: the object to pack is grown by this much on every side (m, not in
    # height) in the planner's model, for J and for G. The MPC does not place it to the
    # millimetre: a pose that fits with no room to spare is approached a centimetre off and
    # lands on a neighbour's edge; padded, such a pose costs what pushing that neighbour costs.
    object_padding: float = 0.004
    # Beyond the paper: the pump housing above the object (PUMP_NOZZLE_LENGTH above its top)
    # goes below the walls' top when the object is shorter than the walls minus the nozzle;
    # its disc, this radius (the housing's 4 cm and 4 mm of room), must then fit inside the
    # walls too. Without it the housing can land on the rim with the carton 2 cm above the
    # floor (the disc crossed a wall, by up to 4.6 mm, at 11 of the poses planned for 16
    # generated scenes). 0 = ignore the tool.
    tool_radius: float = panda.TOOL_CLEARANCE_RADIUS
    # Beyond the paper: the arm brings the object down from above, so a sample whose footprint
    # covers a centimetre of a neighbour's flat top is one the object lands on, though the
    # teleported sample's physics resolves that overlap sideways, for the price of a small
    # push. So the descent_candidates cheapest samples are also brought down (descend): the
    # object, unpadded and a millimetre narrower, held at the sample's x, y and yaw as stiffly
    # as the arm holds it, from just above the highest object under it, at descent_speed and
    # pushed down by descent_force besides its weight, then for descent_settle_steps more.
    # What it stays above the floor by, beyond descent_tolerance, is a rise like any other:
    # w_z times it is added to J, and the answer is the cheapest of these. 0 = the paper's J.
    descent_candidates: int = 16
    descent_speed: float = 0.2  # m/s
    descent_force: float = 10.0  # N
    descent_settle_steps: int = 10
    descent_tolerance: float = 0.003  # m
    # A pose whose descent stays more than this above the floor, beyond descent_tolerance, is
    # blocked: the object is expected to stay up there (1 cm: J's 0.1 at w_z = 10).
    blocked_rise: float = 0.01  # m
    # Beyond the paper: when every descended sample stays up (rises beyond descent_tolerance),
    # this many floor poses whose footprint overlaps the objects' floor shadows least
    # (snug_spots.snug_spots: the gaps a few lattice points wide that uniform samples miss) are
    # scored and brought down as well, and the answer is the cheapest of all the descended.
    # Only then: as candidates from the start they won gaps against walls that the arm then
    # approached onto a wall's rim. 0 = off, the default: the `ideal` table was measured with
    # 16, but in the graph's fault tests the MPC, sent to such an answer (a 90-degree turn of
    # the carton) with plans reaching the robot 60-130 ms late, threw the arm about in
    # PRE-PACK (joint 7 swinging at 4-7 rad/s, past a joint limit).
    fallback_candidates: int = 0
    threads: int = 2  # rollout threads; pinned so results do not depend on the machine
    # Requests above these are capped (and the result says so): a planner that is asked for a
    # billion samples should answer in seconds, not allocate gigabytes.
    max_samples: int = 5000
    max_settle_steps: int = 500

    def __post_init__(self) -> None:
        problems = []
        for name in ("num_samples", "settle_steps", "max_samples", "max_settle_steps",
                     "presettle_steps", "descent_candidates", "descent_settle_steps",
                     "fallback_candidates"):
            value = getattr(self, name)
            low = 0 if name in ("presettle_steps", "descent_candidates",
                                "descent_settle_steps", "fallback_candidates") else 1
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
                problems.append(f"{name} must be an integer >= {low}, got {value!r}")
        if len(self.weights) != 3 or not all(
            math.isfinite(w) and w >= 0.0 for w in self.weights
        ):
            problems.append(f"weights must be 3 finite numbers >= 0, got {self.weights!r}")
        if not (math.isfinite(self.refine_fraction) and 0.0 <= self.refine_fraction < 1.0):
            problems.append(f"refine_fraction must be in [0, 1), got {self.refine_fraction!r}")
        if isinstance(self.refine_elites, bool) or not isinstance(
                self.refine_elites, (int, np.integer)) or self.refine_elites < 1:
            problems.append(f"refine_elites must be an integer >= 1, got {self.refine_elites!r}")
        for name in ("refine_spread_xy", "refine_spread_yaw", "object_padding", "tool_radius",
                     "descent_force", "descent_tolerance", "blocked_rise"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                problems.append(f"{name} must be finite and >= 0, got {value!r}")
        for name in ("beta", "penetration_threshold"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                problems.append(f"{name} must be finite and >= 0, got {value!r}")
        if not (math.isfinite(self.descent_speed) and self.descent_speed > 0.0):
            problems.append(f"descent_speed must be finite and > 0, got {self.descent_speed!r}")
        if not (math.isfinite(self.timestep) and 0.0 < self.timestep <= 0.05):
            problems.append(f"timestep must be in (0, 0.05] s, got {self.timestep!r}")
        if isinstance(self.threads, bool) or not 0 <= int(self.threads) <= 256:
            problems.append(f"threads must be in 0..256, got {self.threads!r}")
        if problems:
            raise ValueError("; ".join(problems))


@dataclass
class Evaluation:
    """Costs of a batch of sampled poses, and where everything ended up."""

    costs: np.ndarray  # (S,) J
    displacement_costs: np.ndarray  # (S,) the sum of weighted displacement norms
    lasting_penetrations: np.ndarray  # (S,) K, pairs of bodies
    settled_positions: np.ndarray  # (S, n_bodies, 3): placed objects in order, then the new one
    settled_quats: np.ndarray  # (S, n_bodies, 4)


@dataclass
class PlacementResult:
    """The planner's answer. Poses are in the world frame, quat (w, x, y, z)."""

    strategy: str
    object_name: str
    pack_pos: np.ndarray  # the pose to pack at: settled x, y, yaw, upright at the sampled height
    pack_quat: np.ndarray
    collision_objects: list[str]  # G: objects in collision at the sampled pose
    cost: float  # J of the chosen sample
    costs: np.ndarray  # J of every sample, in sampling order
    candidate_positions: np.ndarray  # (S, 3) sampled positions
    candidate_yaws: np.ndarray  # (S,) sampled yaws in the container frame, rad
    best_index: int
    sampled_pos: np.ndarray  # the chosen sample as teleported
    sampled_quat: np.ndarray
    settled_pos: np.ndarray  # the chosen sample after M steps, as physics left it
    settled_quat: np.ndarray
    displacement_cost: float
    lasting_penetrations: int
    descent_rise: float  # m the chosen sample stayed above the floor when brought down (nan: not)
    blocked: bool  # its descent stayed up by more than blocked_rise (beyond descent_tolerance)
    descended: np.ndarray  # indices of the samples brought down (the descent_candidates
    #                        cheapest, then any fallback_candidates)
    initial_poses: dict[str, tuple[np.ndarray, np.ndarray]]  # placed objects, pre-settled
    settled_poses: dict[str, tuple[np.ndarray, np.ndarray]]  # every object, after M steps
    num_samples: int
    settle_steps: int
    seed: int
    planning_time: float  # s, wall clock
    notes: list[str] = field(default_factory=list)  # e.g. capped requests

    @property
    def samples_evaluated(self) -> int:
        return len(self.costs)


class PlacementPlanner:
    """Algorithm 1 over one scene's geometry and one object to pack.

    The MuJoCo model (container, the scene's objects as free bodies, the object to pack as a free
    body, no robot) is built once; the poses of the objects come with every plan() call. Not
    thread-safe: one call at a time. Close it (or use it as a context manager) to stop the
    rollout threads, unless the rollout object was passed in.
    """

    def __init__(
        self,
        scene: Scene,
        settings: PlannerSettings | None = None,
        object_to_pack: ObjectSpec | None = None,
        rollout: mujoco.rollout.Rollout | None = None,
    ):
        self.settings = settings or PlannerSettings()
        if object_to_pack is not None and object_to_pack.name != scene.object_to_pack:
            if object_to_pack.name in scene.object_names:
                raise PlanningInputError(
                    f"{object_to_pack.name!r} is already in the container; it cannot be packed")
            scene = dataclasses.replace(
                scene, object_specs={**scene.object_specs, object_to_pack.name: object_to_pack},
                object_to_pack=object_to_pack.name)
        self.scene = scene
        self.container = scene.container
        self.object_spec = scene.object_to_pack_spec
        self.object_name = self.object_spec.name
        self.placed_names = list(scene.object_names)
        self._body_names = [*self.placed_names, self.object_name]
        self._check_fits()

        self.model = self._build_model()
        m = self.model
        self._nstate = mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        qpos_offset = mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_TIME)  # time comes first
        self._body_ids = np.array([m.body(n).id for n in self._body_names])
        self._qpos_adr = np.array([m.joint(f"{n}_joint").qposadr[0] for n in self._body_names])
        self._state_pos = qpos_offset + self._qpos_adr[:, None] + np.arange(3)  # (n_bodies, 3)
        self._state_quat = qpos_offset + self._qpos_adr[:, None] + 3 + np.arange(4)
        self._object_geom = m.body(self.object_name).geomadr[0]

        # The M steps run without sensors (they do not act on the physics); K is read by a probe
        # step at the settled states whose solve is discarded, so it does no solver iterations.
        self._step_model = copy.copy(m)
        self._step_model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_SENSOR)
        self._probe_model = copy.copy(m)
        self._probe_model.opt.iterations = 0

        self._threads = int(self.settings.threads)
        self._owns_rollout = rollout is None
        self._rollout = rollout or mujoco.rollout.Rollout(nthread=self._threads)
        # One MjData per rollout thread (the calling thread when threads is 0).
        self._thread_data = [mujoco.MjData(m) for _ in range(max(1, self._threads))]
        self._data = mujoco.MjData(m)  # for initial states and collision checks
        self._buffers: dict[tuple[int, int], tuple[np.ndarray, ...]] = {}
        self._descent_models: list[mujoco.MjModel] = []  # built on first use, one per candidate

    @property
    def settings(self) -> PlannerSettings:
        return self._settings

    @settings.setter
    def settings(self, settings: PlannerSettings) -> None:
        """New cost weights, sample counts and caps apply from the next plan; the timestep and
        the thread count shape the model and the thread pool, so they cannot change."""
        current = getattr(self, "_settings", None)
        if current is not None and (settings.timestep, settings.threads,
                                    settings.object_padding) != (
                current.timestep, current.threads, current.object_padding):
            raise ValueError("timestep, threads and object_padding are fixed when the planner "
                             "is built")
        self._settings = settings

    # ---- model ---------------------------------------------------------------------------------
    def _build_model(self) -> mujoco.MjModel:
        # No ground plane: the container floor carries everything, and an object pushed out of
        # the container should fall (and cost) rather than rest beside it.
        spec = build_scene_spec(self.scene, timestep=self.settings.timestep,
                                include_ground=False)
        parking = self.container.container_to_world(np.array([0.0, 0.0, _PARKING_HEIGHT]))
        add_object(spec, _padded(self.object_spec, self.settings.object_padding),
                   self.object_name, parking, self.container.quat)
        # Contact sensors for K: one per pair of bodies that can penetrate each other, each
        # reporting (number of contacts, deepest distance) of that pair.
        self._sensor_pairs = [
            (a, b) for i, a in enumerate(self._body_names) for b in self._body_names[i + 1:]
        ] + [(a, "container") for a in self._body_names]
        data_found_dist = (1 << int(mujoco.mjtConDataField.mjCONDATA_FOUND)) | (
            1 << int(mujoco.mjtConDataField.mjCONDATA_DIST))
        reduce_mindist = 1
        for a, b in self._sensor_pairs:
            spec.add_sensor(
                name=f"contact_{a}__{b}", type=mujoco.mjtSensor.mjSENS_CONTACT,
                objtype=mujoco.mjtObj.mjOBJ_BODY, objname=a,
                reftype=mujoco.mjtObj.mjOBJ_BODY, refname=b,
                intprm=[data_found_dist, reduce_mindist, 1])
        model = spec.compile()
        # Sparse constraint Jacobians: each contact touches at most two free bodies (12 of the
        # dofs), and MuJoCo's automatic choice (dense below 60 dofs) was 1.5x slower here, with
        # the same sample ranking (Spearman 0.98 against dense on generated scenes).
        model.opt.jacobian = mujoco.mjtJacobian.mjJAC_SPARSE
        model.opt.tolerance = SOLVER_TOLERANCE
        return model

    def _build_descent_model(self) -> mujoco.MjModel:
        """The scene with the object to pack (1 mm narrower) on one slide joint along the
        container's z, pushed by a motor: the arm's stiff hold, at the x, y and yaw that each
        copy's body pose gives it."""
        spec = build_scene_spec(self.scene, timestep=self.settings.timestep,
                                include_ground=False)
        body = add_object(spec, _padded(self.object_spec, -_DESCENT_SIDE_CLEARANCE),
                          self.object_name, free=False)
        joint = f"{self.object_name}_descent"
        body.add_joint(name=joint, type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0.0, 0.0, 1.0])
        spec.add_actuator(name="descent_push", target=joint, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        model = spec.compile()
        model.opt.jacobian = mujoco.mjtJacobian.mjJAC_SPARSE  # as in _build_model
        model.opt.tolerance = SOLVER_TOLERANCE
        return model

    def _descent_models_for(self, count: int) -> list[mujoco.MjModel]:
        if not self._descent_models:
            model = self._build_descent_model()
            self._descent_models.append(model)
            self._descent_data = [mujoco.MjData(model) for _ in range(max(1, self._threads))]
            self._descent_scratch = mujoco.MjData(model)
            qpos_offset = mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_TIME)
            self._descent_joint = model.joint(f"{self.object_name}_descent").id
            self._descent_slide = qpos_offset + model.jnt_qposadr[self._descent_joint]
            self._descent_body = model.body(self.object_name).id
        while len(self._descent_models) < count:
            self._descent_models.append(copy.copy(self._descent_models[0]))
        return self._descent_models[:count]

    def descend(self, start: np.ndarray, positions: np.ndarray,
                quats: np.ndarray) -> np.ndarray:
        """How far (m) the object stays above each floor pose (world, (k, 3) and (k, 4)) when
        brought down onto it held upright; see descent_candidates. It starts just above the
        highest object under its footprint, at descent_speed, the speed its weight and
        descent_force reach against the slide's damping: slowly enough that a flat top it
        meets is met by its bottom face (at 6 ms a step, a fall from above the objects came
        through a box's edge 8 mm deep, and the contact pushed sideways)."""
        positions, quats = np.atleast_2d(positions), np.atleast_2d(quats)
        count = len(positions)
        models = self._descent_models_for(count)
        for model, pos, quat in zip(models, positions, quats, strict=True):
            model.body_pos[self._descent_body] = pos
            model.body_quat[self._descent_body] = quat
        base = models[0]
        settings = self.settings
        speed = float(settings.descent_speed)
        push = float(settings.descent_force) + self.object_spec.mass * float(
            np.linalg.norm(base.opt.gravity))
        base.dof_damping[base.jnt_dofadr[self._descent_joint]] = push / speed
        for model in models[1:]:
            model.dof_damping[:] = base.dof_damping

        boxes = [object_aabb(self.scene, PlacedObject(name, pos, quat))
                 for name, (pos, quat) in self.poses_in(start).items()]
        low = np.array([box[0] for box in boxes]).reshape(-1, 3)
        high = np.array([box[1] for box in boxes]).reshape(-1, 3)
        centres, extents = 0.5 * (low + high), 0.5 * (high - low)
        local = self.container.world_to_container(positions)
        yaws = np.array([self._container_yaw(q) for q in quats])
        reach = np.column_stack(self._reach(yaws))  # (k, 2), the object as it is
        overlaps = np.all(np.abs(local[:, None, :2] - centres[None, :, :2])
                          < reach[:, None, :] + extents[None, :, :2], axis=2)  # (k, n)
        tops = np.where(overlaps, (centres[:, 2] + extents[:, 2])[None, :], 0.0)
        lifts = (tops.max(axis=1) if tops.size else np.zeros(count)) + _DESCENT_START_GAP

        scratch = self._descent_scratch
        mujoco.mj_resetData(base, scratch)
        placed_qpos = 7 * len(self.placed_names)  # free joints first, in the same order
        mujoco.mj_setState(self.model, self._data, start, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        scratch.qpos[:placed_qpos] = self._data.qpos[:placed_qpos]
        scratch.qvel[base.jnt_dofadr[self._descent_joint]] = -speed
        state = np.empty(mujoco.mj_stateSize(base, mujoco.mjtState.mjSTATE_FULLPHYSICS))
        mujoco.mj_getState(base, scratch, state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        initial = np.tile(state, (count, 1))
        initial[:, self._descent_slide] = lifts  # the slide's 0 is the sampled floor pose
        # Long enough to come down from the highest start, and a few steps to settle.
        steps = int(math.ceil(lifts.max() / (speed * base.opt.timestep))) + int(
            settings.descent_settle_steps)
        control = np.full((count, 1, 1), -float(settings.descent_force))
        states, _ = self._rollout.rollout(
            models, self._descent_data, initial, control, nstep=steps,
            initial_warmstart=np.zeros((count, base.nv)))
        heights = states[:, -1, self._descent_slide]
        return np.where(np.isfinite(heights), heights, np.inf)

    def _check_fits(self) -> None:
        reach_x, reach_y = self._reach(np.array([0.0, 0.5 * np.pi]))
        half_width, half_length = 0.5 * self.container.width, 0.5 * self.container.length
        if np.all((reach_x > half_width) | (reach_y > half_length)):
            raise PlanningInputError(
                f"{self.object_name} ({self.object_spec.shape} {self.object_spec.size}) does not "
                f"fit upright on the {self.container.width} x {self.container.length} m floor")

    def _reach(self, yaws: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Half extents, along the container's x and y, of the footprint at each yaw."""
        obj = self.object_spec
        if obj.shape == "cylinder":
            return np.full(len(yaws), obj.radius), np.full(len(yaws), obj.radius)
        half_x, half_y = obj.half_extents[:2]
        cos, sin = np.abs(np.cos(yaws)), np.abs(np.sin(yaws))
        return half_x * cos + half_y * sin, half_x * sin + half_y * cos

    # ---- sampling ------------------------------------------------------------------------------
    def sample_poses(self, count: int, rng: np.random.Generator):
        """`count` upright poses on the floor: (positions (n, 3), quats (n, 4), yaws (n,))."""
        yaws = rng.uniform(-np.pi, np.pi, count)
        unit = rng.uniform(-1.0, 1.0, (count, 2))
        room_x, room_y = self._room(yaws)
        return self._poses_at(unit * np.column_stack([room_x, room_y]), yaws)

    def sample_poses_near(self, centres: np.ndarray, centre_yaws: np.ndarray, count: int,
                          rng: np.random.Generator):
        """`count` upright floor poses scattered around the given ones (world positions
        (k, 3), container-frame yaws (k,)), taken in turn; clipped to the floor."""
        pick = np.arange(count) % len(centres)
        local = self.container.world_to_container(np.asarray(centres)[pick])[:, :2]
        local = local + rng.normal(0.0, self.settings.refine_spread_xy, (count, 2))
        yaws = np.asarray(centre_yaws)[pick] + rng.normal(0.0, self.settings.refine_spread_yaw,
                                                          count)
        yaws = (yaws + np.pi) % (2.0 * np.pi) - np.pi
        room_x, room_y = self._room(yaws)
        local = np.clip(local, -np.column_stack([room_x, room_y]),
                        np.column_stack([room_x, room_y]))
        return self._poses_at(local, yaws)

    def _room(self, yaws: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """How far the centre may go from the floor's centre along x and y at each yaw: the
        footprint, and the tool's disc where it goes below the walls' top, stay inside. A yaw
        at which the footprint is wider than the floor is kept at the centre line: it collides
        with the walls and its cost says so."""
        reach_x, reach_y = self._reach(yaws)
        if self.object_spec.height + panda.PUMP_NOZZLE_LENGTH < self.container.wall_height:
            reach_x = np.maximum(reach_x, self.settings.tool_radius)  # the tool goes in too
            reach_y = np.maximum(reach_y, self.settings.tool_radius)
        return (np.maximum(0.0, 0.5 * self.container.width - reach_x),
                np.maximum(0.0, 0.5 * self.container.length - reach_y))

    def _poses_at(self, local_xy: np.ndarray, yaws: np.ndarray):
        """(positions, quats, yaws) of upright floor poses at container-frame x, y and yaw."""
        local = np.column_stack([local_xy, np.full(len(yaws), 0.5 * self.object_spec.height)])
        positions = self.container.container_to_world(local)
        quats = _compose_yaw(np.asarray(self.container.quat, dtype=float), yaws)
        return positions, quats, yaws

    # ---- evaluation ----------------------------------------------------------------------------
    def start_state(self, object_poses: Mapping[str, Pose] | None) -> np.ndarray:
        """The FULLPHYSICS state every sample starts from: the placed objects at the given poses
        (default: the scene's), settled for presettle_steps and then at rest, the object to pack
        parked. Raises PlanningInputError on missing or non-finite poses."""
        poses = self._checked_poses(object_poses)
        m, d = self.model, self._data
        mujoco.mj_resetData(m, d)
        for name, adr in zip(self.placed_names, self._qpos_adr[:-1], strict=True):
            pos, quat = poses[name]
            d.qpos[adr:adr + 3] = pos
            d.qpos[adr + 3:adr + 7] = quat
        state = np.empty(self._nstate)
        mujoco.mj_getState(m, d, state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        steps = int(self.settings.presettle_steps)
        if steps > 0:
            settled, _ = self._rollout.rollout(self._step_model, self._thread_data, state[None],
                                               nstep=steps, initial_warmstart=np.zeros((1, m.nv)))
            mujoco.mj_setState(m, d, settled[0, -1], mujoco.mjtState.mjSTATE_FULLPHYSICS)
            d.qvel[:] = 0.0
            d.time = 0.0
            mujoco.mj_getState(m, d, state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        return state

    def poses_in(self, state: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """name -> (pos, quat) of the placed objects in a state vector."""
        return {name: (state[self._state_pos[i]].copy(), state[self._state_quat[i]].copy())
                for i, name in enumerate(self.placed_names)}

    def evaluate(self, object_poses: Mapping[str, Pose] | None, positions: np.ndarray,
                 quats: np.ndarray, settle_steps: int | None = None) -> Evaluation:
        """J of each teleported pose (positions (S, 3), quats (S, 4)) after settle_steps steps."""
        return self._evaluate(self.start_state(object_poses), positions, quats,
                              int(settle_steps or self.settings.settle_steps))

    def teleported(self, start: np.ndarray, positions: np.ndarray, quats: np.ndarray,
                   out: np.ndarray | None = None) -> np.ndarray:
        """Initial states (S, nstate): start with the object to pack at each pose."""
        positions, quats = np.atleast_2d(positions), np.atleast_2d(quats)
        out = np.empty((len(positions), self._nstate)) if out is None else out
        out[:] = start
        out[:, self._state_pos[-1]] = positions
        out[:, self._state_quat[-1]] = quats
        return out

    def _evaluate(self, start: np.ndarray, positions: np.ndarray, quats: np.ndarray,
                  steps: int) -> Evaluation:
        count = len(np.atleast_2d(positions))
        initial, warmstart, states, sensors, settled, probe_states, probe_sensors = (
            self._batch_buffers(count, steps))
        self.teleported(start, positions, quats, out=initial)
        self._rollout.rollout(self._step_model, self._thread_data, initial, nstep=steps,
                              initial_warmstart=warmstart, state=states, sensordata=sensors,
                              chunk_size=ROLLOUT_CHUNK_SIZE)
        settled[:] = states[:, -1]
        # A sensor row is computed at the state before its step: the probe's row 0 is the
        # settled configuration (see module).
        self._rollout.rollout(self._probe_model, self._thread_data, settled, nstep=1,
                              initial_warmstart=warmstart, state=probe_states,
                              sensordata=probe_sensors, chunk_size=ROLLOUT_CHUNK_SIZE)
        settled_positions = settled[:, self._state_pos]  # (S, n_bodies, 3)
        settled_quats = settled[:, self._state_quat]
        moved = settled_positions - initial[:, self._state_pos]  # (S, n_bodies, 3)
        # The object to pack was teleported onto the floor and sinks into its soft contact by
        # the same fraction of a millimetre wherever it lands: not a disturbance. Rising is.
        moved[:, -1, 2] = np.maximum(moved[:, -1, 2], 0.0)
        weighted = moved * np.asarray(self.settings.weights)
        displacement = np.linalg.norm(weighted, axis=2).sum(axis=1)
        pairs = probe_sensors[:, 0].reshape(count, -1, 2)  # (found, deepest distance) per pair
        penetrating = (pairs[:, :, 0] > 0) & (
            pairs[:, :, 1] < -self.settings.penetration_threshold)
        lasting = penetrating.sum(axis=1)
        costs = displacement + self.settings.beta * lasting
        # A sample whose physics diverged (NaN, or MuJoCo's reset after a bad acceleration) must
        # never be chosen; argmin would pick a NaN.
        costs[~np.isfinite(costs)] = np.inf
        return Evaluation(costs=costs,
                          displacement_costs=displacement, lasting_penetrations=lasting,
                          settled_positions=settled_positions.copy(),
                          settled_quats=settled_quats.copy())

    def collisions_at(self, object_poses: Mapping[str, Pose] | None, pos: Sequence[float],
                      quat: Sequence[float]) -> list[str]:
        """G: the placed objects in contact (penetrating) with the object to pack at a pose."""
        return self._collisions(self.start_state(object_poses), pos, quat)

    def _collisions(self, start: np.ndarray, pos: Sequence[float],
                    quat: Sequence[float]) -> list[str]:
        state = start.copy()
        state[self._state_pos[-1]] = pos
        state[self._state_quat[-1]] = quat
        m, d = self.model, self._data
        mujoco.mj_setState(m, d, state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        mujoco.mj_fwdPosition(m, d)  # kinematics and collision detection
        ncon = d.ncon
        penetrating = d.contact.dist[:ncon] < 0.0
        bodies = m.geom_bodyid[d.contact.geom[:ncon]][penetrating]  # (n, 2)
        object_body = self._body_ids[-1]
        touching = set(bodies[bodies[:, 0] == object_body, 1]) | set(
            bodies[bodies[:, 1] == object_body, 0])
        return [name for name, body in zip(self.placed_names, self._body_ids[:-1], strict=True)
                if body in touching]

    def _batch_buffers(self, count: int, steps: int) -> tuple[np.ndarray, ...]:
        """Rollout arrays, reused while the batch shape repeats (the usual case)."""
        key = (count, steps)
        if key not in self._buffers:
            if len(self._buffers) >= 4:  # a plan uses two shapes (its two rounds)
                self._buffers.clear()
            self._buffers[key] = (
                np.empty((count, self._nstate)),
                np.zeros((count, self.model.nv)),  # qacc warm-start: zero for every sample
                np.empty((count, steps, self._nstate)),
                np.empty((count, steps, self.model.nsensordata)),  # not computed: sensors off
                np.empty((count, self._nstate)),  # settled states, contiguous for the probe
                np.empty((count, 1, self._nstate)),
                np.empty((count, 1, self.model.nsensordata)),
            )
        return self._buffers[key]

    # ---- planning ------------------------------------------------------------------------------
    def plan(self, object_poses: Mapping[str, Pose] | None = None, *,
             num_samples: int | None = None, settle_steps: int | None = None, seed: int = 0,
             strategy: str = STRATEGY_PHYSICS_INFORMED) -> PlacementResult:
        """Algorithm 1 (or the random baseline) from the given poses (default: the scene's).

        object_poses: name -> (pos, quat wxyz) for every placed object of the scene; other names
        (e.g. the object to pack, held by the robot) are ignored. Deterministic in seed.
        """
        start = time.perf_counter()
        if strategy not in STRATEGIES:
            raise PlanningInputError(f"unknown strategy {strategy!r}; expected one of "
                                     f"{list(STRATEGIES)}")
        notes: list[str] = []
        samples = self._count("num_samples", num_samples, self.settings.num_samples,
                              self.settings.max_samples, notes)
        steps = self._count("settle_steps", settle_steps, self.settings.settle_steps,
                            self.settings.max_settle_steps, notes)
        if strategy == STRATEGY_RANDOM:
            samples = 1  # one uninformed pose; it is still simulated so that its cost is known
        start_state = self.start_state(object_poses)
        rng = np.random.default_rng(int(seed) & 0xFFFF_FFFF_FFFF_FFFF)  # any int64 seed
        refined = 0 if strategy == STRATEGY_RANDOM else int(
            round(samples * self.settings.refine_fraction))
        positions, quats, yaws = self.sample_poses(samples - refined, rng)
        evaluation = self._evaluate(start_state, positions, quats, steps)
        if refined and np.isfinite(evaluation.costs).any():
            evaluation, positions, quats, yaws = self._refine(
                start_state, evaluation, positions, quats, yaws, refined, steps, rng)
        if not np.isfinite(evaluation.costs).any():
            raise PlanningInputError("the physics diverged in every sample: check the state "
                                     "(objects far inside each other?) and the timestep")
        costs = evaluation.costs.copy()
        descent_rise, probed = math.nan, np.arange(0)
        best = int(np.argmin(costs))  # first of equal costs: deterministic
        if strategy != STRATEGY_RANDOM and self.settings.descent_candidates > 0:
            finite = np.flatnonzero(np.isfinite(costs))
            probed = finite[np.argsort(costs[finite], kind="stable")][
                :self.settings.descent_candidates]
            rises = self.descend(start_state, positions[probed], quats[probed])
            costs[probed] += self.settings.weights[2] * np.maximum(
                0.0, rises - self.settings.descent_tolerance)
            if self.settings.fallback_candidates and np.all(
                    rises > self.settings.descent_tolerance):
                before = len(costs)
                evaluation, positions, quats, yaws, costs, probed, rises = self._snug_round(
                    start_state, evaluation, positions, quats, yaws, costs, probed, rises,
                    steps)
                notes.append(f"every descent stayed up: {len(costs) - before} snug floor "
                             f"poses scored and brought down too")
            if np.isfinite(costs[probed]).any():
                # Among the probed only: the others' J is a lower bound of what they would cost.
                pick = int(np.argmin(costs[probed]))
                best, descent_rise = int(probed[pick]), float(rises[pick])
        sampled_pos, sampled_quat = positions[best].copy(), quats[best].copy()
        settled_pos = evaluation.settled_positions[best, -1].copy()
        settled_quat = evaluation.settled_quats[best, -1].copy()
        if strategy == STRATEGY_RANDOM:
            pack_pos, pack_quat = sampled_pos, sampled_quat
        else:
            pack_pos, pack_quat = self._upright_on_floor(settled_pos, settled_quat)
        settled_poses = {
            name: (evaluation.settled_positions[best, i].copy(),
                   evaluation.settled_quats[best, i].copy())
            for i, name in enumerate(self._body_names)}
        return PlacementResult(
            strategy=strategy, object_name=self.object_name,
            pack_pos=pack_pos, pack_quat=pack_quat,
            collision_objects=self._collisions(start_state, sampled_pos, sampled_quat),
            cost=float(costs[best]), costs=costs,
            candidate_positions=positions, candidate_yaws=yaws, best_index=best,
            sampled_pos=sampled_pos, sampled_quat=sampled_quat,
            settled_pos=settled_pos, settled_quat=settled_quat,
            displacement_cost=float(evaluation.displacement_costs[best]),
            lasting_penetrations=int(evaluation.lasting_penetrations[best]),
            descent_rise=descent_rise, descended=probed,
            blocked=bool(descent_rise - self.settings.descent_tolerance
                         > self.settings.blocked_rise),  # nan (not descended): False
            initial_poses=self.poses_in(start_state), settled_poses=settled_poses,
            num_samples=samples, settle_steps=steps, seed=int(seed),
            planning_time=time.perf_counter() - start, notes=notes)

    def _snug_round(self, start_state, evaluation, positions, quats, yaws, costs, probed, rises,
                    steps):
        """Score and bring down the snug spots of the start state (fallback_candidates), and
        append them to the candidates (evaluation, poses, costs with their rises, probed)."""
        placed = [PlacedObject(name, tuple(map(float, pos)), tuple(map(float, quat)))
                  for name, (pos, quat) in self.poses_in(start_state).items()]
        xy, spot_yaws, _ = snug_spots(dataclasses.replace(self.scene, placed_objects=placed),
                                      self._room, self.settings.fallback_candidates)
        if not len(spot_yaws):
            return evaluation, positions, quats, yaws, costs, probed, rises
        spot_positions, spot_quats, spot_yaws = self._poses_at(xy, spot_yaws)
        spots = self._evaluate(start_state, spot_positions, spot_quats, steps)
        spot_rises = self.descend(start_state, spot_positions, spot_quats)
        spot_costs = spots.costs + self.settings.weights[2] * np.maximum(
            0.0, spot_rises - self.settings.descent_tolerance)
        first = len(costs)
        both = Evaluation(*(np.concatenate([getattr(evaluation, f.name), getattr(spots, f.name)])
                            for f in dataclasses.fields(Evaluation)))
        return (both, np.concatenate([positions, spot_positions]),
                np.concatenate([quats, spot_quats]), np.concatenate([yaws, spot_yaws]),
                np.concatenate([costs, spot_costs]),
                np.concatenate([probed, first + np.arange(len(spot_costs))]),
                np.concatenate([rises, spot_rises]))

    def _refine(self, start_state: np.ndarray, first: Evaluation, positions: np.ndarray,
                quats: np.ndarray, yaws: np.ndarray, count: int, steps: int,
                rng: np.random.Generator):
        """A second round of `count` samples around the settled poses of the best of the first
        round; returns the evaluation and poses of both rounds, in sampling order."""
        finite = np.flatnonzero(np.isfinite(first.costs))
        elites = finite[np.argsort(first.costs[finite], kind="stable")][
            :self.settings.refine_elites]
        centres = first.settled_positions[elites, -1]
        centre_yaws = np.array([self._container_yaw(q) for q in first.settled_quats[elites, -1]])
        near_positions, near_quats, near_yaws = self.sample_poses_near(
            centres, centre_yaws, count, rng)
        second = self._evaluate(start_state, near_positions, near_quats, steps)
        both = Evaluation(*(np.concatenate([getattr(first, f.name), getattr(second, f.name)])
                            for f in dataclasses.fields(Evaluation)))
        return (both, np.concatenate([positions, near_positions]),
                np.concatenate([quats, near_quats]), np.concatenate([yaws, near_yaws]))

    def _container_yaw(self, quat: np.ndarray) -> float:
        """Heading (rad, container frame) of an orientation: the yaw its upright pose keeps."""
        container = self.container
        rotation = np.zeros(9)
        mujoco.mju_quat2Mat(rotation, quat)
        axes = container.rotation.T @ rotation.reshape(3, 3)  # its axes in the container frame
        x_axis = axes[:, 0]
        if math.hypot(x_axis[0], x_axis[1]) > 1e-6:
            return math.atan2(x_axis[1], x_axis[0])
        # x axis vertical (it fell on its side): its y axis gives the heading
        return math.atan2(axes[1, 1], axes[0, 1]) - 0.5 * math.pi

    def settled_scene(self, result: PlacementResult) -> Scene:
        """The scene after the chosen sample settled, the packed object included as placed."""
        placed = [PlacedObject(name, tuple(map(float, pos)), tuple(map(float, quat)))
                  for name, (pos, quat) in result.settled_poses.items()]
        return dataclasses.replace(self.scene, scene_id=f"{self.scene.scene_id}_settled",
                                   placed_objects=placed)

    def _upright_on_floor(self, pos: np.ndarray, quat: np.ndarray):
        """The pose at (x, y) of pos, upright with the yaw of quat, centre at the sampled height,
        moved back into the samples' room: settling can push the object closer to a wall
        than the tool can follow it (seen: 8 mm inside tool_radius)."""
        container = self.container
        local = container.world_to_container(pos)
        yaw = self._container_yaw(quat)
        room_x, room_y = self._room(np.array([yaw]))
        local[0] = np.clip(local[0], -room_x[0], room_x[0])
        local[1] = np.clip(local[1], -room_y[0], room_y[0])
        local[2] = 0.5 * self.object_spec.height
        return (container.container_to_world(local),
                _compose_yaw(np.asarray(container.quat, dtype=float), np.array([yaw]))[0])

    @staticmethod
    def _count(name: str, requested, default: int, cap: int, notes: list[str]) -> int:
        if requested is None:
            return default
        if isinstance(requested, bool) or not isinstance(requested, (int, np.integer)):
            raise PlanningInputError(f"{name} must be an integer, got {requested!r}")
        if requested < 1:
            raise PlanningInputError(f"{name} must be at least 1, got {requested} (0 in a "
                                     f"request means the default, {default})")
        if requested > cap:
            notes.append(f"{name} {requested} capped to {cap}")
            return cap
        return int(requested)

    def _checked_poses(self, object_poses: Mapping[str, Pose] | None) -> dict[str, Pose]:
        if object_poses is None:
            return {p.name: (np.asarray(p.pos, float), np.asarray(p.quat, float))
                    for p in self.scene.placed_objects}
        missing = [name for name in self.placed_names if name not in object_poses]
        if missing:
            raise PlanningInputError(
                f"the state has no pose for {missing} (the scene's objects are "
                f"{self.placed_names}; state has {sorted(object_poses)})")
        checked = {}
        for name in self.placed_names:
            pos, quat = (np.asarray(v, dtype=float) for v in object_poses[name])
            if pos.shape != (3,) or quat.shape != (4,):
                raise PlanningInputError(f"pose of {name}: expected 3 + 4 numbers, got "
                                         f"{pos.shape} + {quat.shape}")
            if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(quat))):
                raise PlanningInputError(f"pose of {name} is not finite (pos {pos.tolist()}, "
                                         f"quat {quat.tolist()}): fix the state source")
            norm = float(np.linalg.norm(quat))
            if norm < 1e-6:
                raise PlanningInputError(f"pose of {name}: zero quaternion {quat.tolist()}")
            checked[name] = (pos, quat / norm)
        return checked

    # ---- life cycle ----------------------------------------------------------------------------
    def close(self) -> None:
        if self._owns_rollout and self._rollout is not None:
            self._rollout.close()
        self._rollout = None

    def __enter__(self) -> PlacementPlanner:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _padded(obj: ObjectSpec, padding: float) -> ObjectSpec:
    """The object grown by `padding` sideways (box x and y, cylinder radius), same height."""
    if padding == 0.0:
        return obj
    if obj.shape == "box":
        x, y, z = obj.size
        return dataclasses.replace(obj, size=(x + 2.0 * padding, y + 2.0 * padding, z))
    radius, height = obj.size
    return dataclasses.replace(obj, size=(radius + padding, height))


def _compose_yaw(base_quat: np.ndarray, yaws: np.ndarray) -> np.ndarray:
    """base_quat * (rotation by each yaw about z), as (n, 4) quaternions (w, x, y, z)."""
    half = 0.5 * np.asarray(yaws, dtype=float)
    yaw_quats = np.column_stack([np.cos(half), np.zeros_like(half), np.zeros_like(half),
                                 np.sin(half)])
    w0, v0 = base_quat[0], base_quat[1:]
    w1, v1 = yaw_quats[:, 0], yaw_quats[:, 1:]
    w = w0 * w1 - v1 @ v0
    v = w0 * v1 + w1[:, None] * v0 + np.cross(v0, v1)
    return np.column_stack([w, v])
