"""The packing task's residuals and their per-stage weights (the paper's Table, from YAML).

Each residual r enters the running cost as w * 0.5 * (r / scale)^2, and the terminal cost with
w_f. Residuals are evaluated for a whole trajectory at once (arrays over time), together with
their Jacobians with respect to the optimiser's reduced state and the controls: the parts that
come from sensors (held object position and z axis, tip force) use the finite-difference sensor
Jacobians of the dynamics derivatives; the others are analytic.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from packitin_core import panda

STAGES = ("PRE_PACK", "INSERT", "FINE_TUNE")
RESIDUALS = ("pos_x", "pos_y", "pos_z", "upright", "yaw", "ee_force", "rjl", "rjv",
             "velocity_limit", "obstacle_repulsion", "wall_clearance", "approach_height",
             "path", "control")
# Residuals a weights file may leave out (weight 0): not in the paper's Table.
OPTIONAL_RESIDUALS = ("yaw", "velocity_limit", "wall_clearance", "approach_height", "path")
DEFAULT_WEIGHTS = Path(__file__).resolve().parent.parent / "config" / "weights.yaml"
JOINT_MID = 0.5 * (panda.JOINT_LOWER + panda.JOINT_UPPER)
# velocity_limit's free band: this fraction of the Panda's joint velocity limits. Below the
# limits themselves, as the hardware's PD lags the plan and the MPC's model is not the robot.
VELOCITY_LIMIT_FRACTION = 0.8


@dataclass(frozen=True)
class StageWeights:
    """Running (w) and terminal (w_f) weights of one stage, per residual component."""

    running: dict[str, np.ndarray]
    terminal: dict[str, np.ndarray]


@dataclass(frozen=True)
class Weights:
    stages: dict[str, StageWeights]
    scales: dict[str, float]
    or_decay_steps: int
    # INSERT weights multiplied by factor ** k on the k-th retry (after k stalls): {residual: f}
    insert_retry_factors: dict[str, float] = field(default_factory=dict)


def _components(name: str) -> int:
    return {"ee_force": 3, "rjl": 7, "rjv": 7, "velocity_limit": 7, "control": 7, "upright": 2,
            "wall_clearance": 4, "path": 5}.get(name, 1)


def load_weights(path: str | Path | None = None) -> Weights:
    """Read and check a weights file (default: the packaged config/weights.yaml)."""
    path = Path(path) if path else DEFAULT_WEIGHTS
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, UnicodeDecodeError) as error:
        raise ValueError(f"{path}: cannot be read ({error})") from None
    except yaml.YAMLError as error:  # the line and column, not a traceback
        raise ValueError(f"{path}: not valid YAML: {' '.join(str(error).split())}") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: must be a mapping with stages, scales, ...")
    stages = {}
    for stage in STAGES:
        entry = (data.get("stages") or {}).get(stage)
        if not isinstance(entry, dict):
            raise ValueError(f"{path}: stages.{stage} is missing")
        running, terminal = {}, {}
        for name in RESIDUALS:
            if name in OPTIONAL_RESIDUALS and name not in entry:
                running[name] = terminal[name] = np.zeros(_components(name))
                continue
            if name not in entry or not isinstance(entry[name], dict) \
                    or not {"w", "w_f"} <= set(entry[name]):
                raise ValueError(f"{path}: stages.{stage}.{name} needs w and w_f")
            n = _components(name)
            for key, out in (("w", running), ("w_f", terminal)):
                value = np.broadcast_to(np.asarray(entry[name][key], float), (n,)).copy() \
                    if name != "obstacle_repulsion" else np.asarray([entry[name][key]], float)
                if value.shape[0] != n or np.any(value < 0) or not np.all(np.isfinite(value)):
                    raise ValueError(f"{path}: stages.{stage}.{name}.{key} must be {n} "
                                     f"non-negative numbers")
                out[name] = value
        stages[stage] = StageWeights(running, terminal)
    given = data.get("scales") or {}
    if not isinstance(given, dict) or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in given.values()):
        raise ValueError(f"{path}: scales must map residual names to numbers")
    scales = {name: float(given.get(key, 1.0))
              for name, key in (("pos_x", "pos"), ("pos_y", "pos"), ("pos_z", "pos"),
                                ("upright", "upright"), ("yaw", "yaw"),
                                ("ee_force", "ee_force"), ("rjl", "rjl"),
                                ("rjv", "rjv"), ("velocity_limit", "velocity_limit"),
                                ("obstacle_repulsion", "obstacle_repulsion"),
                                ("wall_clearance", "wall_clearance"),
                                ("approach_height", "approach_height"), ("path", "path"),
                                ("control", "control"))}
    if not all(math.isfinite(s) and s > 0 for s in scales.values()):
        raise ValueError(f"{path}: scales must be positive finite numbers")
    factors = data.get("insert_retry_factors") or {}
    if not isinstance(factors, dict) or not set(factors) <= set(RESIDUALS):
        raise ValueError(f"{path}: insert_retry_factors must map residual names to factors")
    retry_factors = {}
    for name, value in factors.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)) \
                or not 0.0 <= value <= 1.0:
            raise ValueError(f"{path}: insert_retry_factors.{name} must be in [0, 1]")
        retry_factors[name] = float(value)
    decay = data.get("or_decay_steps", 800)
    if isinstance(decay, bool) or not isinstance(decay, int) or decay < 1:
        raise ValueError(f"{path}: or_decay_steps must be an integer >= 1, got {decay!r}")
    return Weights(stages, scales, decay, retry_factors)


@dataclass(frozen=True)
class WallClearance:
    """Where the tool's housing may go: the container's inner walls and their top.

    The housing is a cylinder of `housing_radius` from `housing_offset` to `housing_offset +
    housing_length` above the held object's centre along its z axis. Once its bottom is lower
    than `band` above the walls' top (the residual fades in from there to the top), each of its
    ends keeps `margin` from each inner wall face: the ends bound the part at the rim's height
    whichever way the tool leans. Beyond the margin the residual grows like a hinge that
    saturates at `saturation`. The MPC's tip force sensor does not feel the housing, and a
    housing landing on a rim is what stopped the robot (a force failure) in `realistic` runs."""

    centre: np.ndarray          # (3,) world position of the inner floor's centre
    rotation: np.ndarray        # (3, 3) container frame axes in the world (columns)
    half_extent: np.ndarray     # (2,) inner half width (x) and half length (y)
    wall_height: float          # walls' top above the floor
    housing_radius: float
    housing_offset: float       # held object's centre to the housing's bottom, along its z
    housing_length: float
    margin: float = 0.003
    band: float = 0.02
    saturation: float = 0.005

    def residual(self, held_pos: np.ndarray, held_zaxis: np.ndarray) -> np.ndarray:
        """r (T+1, 4): bottom x, y, top x, y (what the cost of every line-search candidate
        needs: no Jacobians)."""
        return self.residual_and_jacobians(held_pos, held_zaxis, jacobians=False)[0]

    def residual_and_jacobians(self, held_pos: np.ndarray, held_zaxis: np.ndarray,
                               jacobians: bool = True):
        """r (T+1, 4) and d r / d held_pos, d r / d held_zaxis (T+1, 4, 3) (None without
        `jacobians`)."""
        n = held_pos.shape[0]
        bottom = (held_pos + self.housing_offset * held_zaxis - self.centre) @ self.rotation
        fade = np.clip(1.0 - (bottom[:, 2] - self.wall_height) / self.band, 0.0, 1.0)
        fading = (fade > 0.0) & (fade < 1.0)
        d_fade = np.where(fading, -1.0 / self.band, 0.0)     # d fade / d bottom z (frame)
        r = np.zeros((n, 4))
        dr_dpos, dr_dz = (np.zeros((n, 4, 3)), np.zeros((n, 4, 3))) if jacobians else (None, None)
        for end, along in enumerate((self.housing_offset,
                                     self.housing_offset + self.housing_length)):
            p = (held_pos + along * held_zaxis - self.centre) @ self.rotation
            closeness = self.margin - (self.half_extent - np.abs(p[:, :2]) - self.housing_radius)
            # A hinge saturating at `saturation`: it keeps the margin near a wall; a housing
            # far outside it (over the rim, or leaning) must not dominate the whole cost.
            c = self.saturation
            tanh = np.tanh(np.maximum(0.0, closeness) / c)
            hinge = c * tanh
            rows = slice(2 * end, 2 * end + 2)
            r[:, rows] = hinge * fade[:, None]
            if not jacobians:
                continue
            # Lateral through the hinge (at this end), vertical through the fade (the bottom's).
            slope = np.where(closeness > 0.0, 1.0 - tanh * tanh, 0.0)
            lateral = np.zeros((n, 2, 3))
            for a in range(2):
                lateral[:, a, a] = np.sign(p[:, a]) * slope[:, a] * fade
            vertical = np.zeros((n, 2, 3))
            vertical[:, :, 2] = hinge * d_fade[:, None]
            # p = R^T (world point - centre): d / d world = (d / d p) R^T
            lateral, vertical = lateral @ self.rotation.T, vertical @ self.rotation.T
            dr_dpos[:, rows] = lateral + vertical
            dr_dz[:, rows] = along * lateral + self.housing_offset * vertical
        return r, dr_dpos, dr_dz


@dataclass(frozen=True)
class ApproachHeight:
    """PRE-PACK's way in: the held object stays above the container's walls until it is over
    the pre-pack pose, and only then goes down to it (whose carton is partly below the walls'
    top). Without it the MPC's path cut the corner: a carton 2-3 cm off sideways came down
    onto a wall's rim or a tall neighbour's side and rested there until the time ran out.

    r = gate * max(0, floor - held z): `floor` is the held object's centre height with its
    bottom `margin` above the walls' top; the gate grows from 0 to 1 between `inner` and
    `outer` of x-y distance to the target."""

    floor: float                # m, world height (the held object's centre)
    inner: float = 0.005        # m, x-y distance to the target within which it may go lower
    outer: float = 0.015        # m, x-y distance beyond which the whole depth counts

    def residual_and_jacobian(self, held_pos: np.ndarray, target_xy: np.ndarray,
                              jacobian: bool = True):
        """r (T+1, 1) and d r / d held_pos (T+1, 1, 3) (None without `jacobian`)."""
        offset = held_pos[:, :2] - np.asarray(target_xy, float)[:2]
        distance = np.hypot(offset[:, 0], offset[:, 1])
        span = self.outer - self.inner
        gate = np.clip((distance - self.inner) / span, 0.0, 1.0)
        depth = np.maximum(0.0, self.floor - held_pos[:, 2])
        r = (gate * depth)[:, None]
        if not jacobian:
            return r, None
        dr = np.zeros((held_pos.shape[0], 1, 3))
        dr[:, 0, 2] = -gate * (depth > 0.0)
        grading = (distance > self.inner) & (distance < self.outer)
        unit = offset / np.maximum(distance, 1e-9)[:, None]
        dr[:, 0, :2] = (depth * grading / span)[:, None] * unit
        return r, dr


@dataclass
class TaskTarget:
    """What the cost asks for in the current stage."""

    stage: str                         # one of STAGES
    target: np.ndarray                 # (3,) goal position of the held object
    repulsed: tuple[int, ...] = ()     # indices (into the model's objects) of the list G
    or_steps_elapsed: int = 0          # MPC steps since INSERT began (for the OR decay)
    yaw_axis: np.ndarray | None = None  # (2,) wanted x axis of the held object in world xy
    approach: bool = False             # PRE-PACK from above: the approach_height residual
    retries: int = 0                   # INSERTs of this goal that stalled before this one
    # An insertion path to follow over the horizon (the path residual): the held object's
    # centre (T+1, 3) and the x, y of its z axis (T+1, 2) at each step. None: no path.
    path_positions: np.ndarray | None = None
    path_zaxis_xy: np.ndarray | None = None


@dataclass
class TrajectoryQuantities:
    """What the residuals need along a trajectory of T + 1 states (and T controls)."""

    held_pos: np.ndarray     # (T+1, 3)
    held_zaxis: np.ndarray   # (T+1, 3)
    tip_force: np.ndarray    # (T+1, 3) tip force sensor, site frame
    q: np.ndarray            # (T+1, 7) arm joints
    qd: np.ndarray           # (T+1, 7)
    objects_xy: np.ndarray   # (T+1, N, 2) objects' positions
    controls: np.ndarray     # (T, 7)
    held_xaxis: np.ndarray | None = None  # (T+1, 3), for the yaw residual


class TaskCost:
    """Residuals, weights and their Gauss-Newton derivatives for the packing task."""

    def __init__(self, weights: Weights, held_weight_in_tip_frame: np.ndarray, nx: int,
                 object_offset: int = 7, walls: WallClearance | None = None,
                 approach: ApproachHeight | None = None):
        self.weights = weights
        self.walls = walls  # None: no wall_clearance residual (its weight is then ignored)
        self.approach = approach  # None: no approach_height residual (likewise)
        self.tip_weight = np.asarray(held_weight_in_tip_frame, float)  # removed from ee_force
        self.nx = nx
        self.nq_r = nx // 2
        self.speed_limits = VELOCITY_LIMIT_FRACTION * panda.VELOCITY_LIMITS  # rad/s
        self.object_offset = object_offset  # first reduced position index of object 0
        self._last_weights: tuple[tuple, dict[str, np.ndarray]] | None = None

    def _weights_over_time(self, target: TaskTarget, T: int) -> dict[str, np.ndarray]:
        """{residual: (T+1, n)} for the target's stage (and OR decay), read-only: the last
        ones are kept, as an iteration asks for them once per candidate with the same target."""
        retries = target.retries if target.stage == "INSERT" else 0
        key = (target.stage, T, target.or_steps_elapsed if target.repulsed else None, retries)
        if self._last_weights is not None and self._last_weights[0] == key:
            return self._last_weights[1]
        stage = self.weights.stages[target.stage]
        out = {}
        for name in RESIDUALS:
            w = np.repeat(stage.running[name][None, :], T + 1, axis=0)
            w[T] = stage.terminal[name]
            if name == "control":
                w[T] = 0.0
            out[name] = w
        if target.repulsed:
            z = max(1, self.weights.or_decay_steps)
            steps = target.or_steps_elapsed + np.arange(T + 1)
            decay = np.maximum(0.0, 1.0 - steps / z)
            out["obstacle_repulsion"] = out["obstacle_repulsion"] * decay[:, None]
        if retries > 0:
            for name, factor in self.weights.insert_retry_factors.items():
                out[name] = out[name] * factor ** retries
        for w in out.values():
            w.setflags(write=False)
        self._last_weights = (key, out)
        return out

    def _approach(self, qt: TrajectoryQuantities, target: TaskTarget, jacobian: bool):
        """approach_height's (r, d r / d held_pos), or None where it does not apply."""
        if self.approach is None or not target.approach:
            return None
        return self.approach.residual_and_jacobian(qt.held_pos, target.target, jacobian)

    def residuals(self, quantities: TrajectoryQuantities, target: TaskTarget,
                  wall_clearance: np.ndarray | None = None,
                  approach_height: np.ndarray | None = None):
        """Residual blocks as {name: (T+1, n)} (control: last row zero); wall_clearance,
        approach_height: their blocks if already evaluated (with their Jacobians)."""
        qt = quantities
        T = qt.controls.shape[0]
        if wall_clearance is None:
            wall_clearance = (self.walls.residual(qt.held_pos, qt.held_zaxis)
                              if self.walls is not None else np.zeros((T + 1, 4)))
        if approach_height is None:
            approach = self._approach(qt, target, jacobian=False)
            approach_height = approach[0] if approach is not None else np.zeros((T + 1, 1))
        blocks = {
            "pos_x": qt.held_pos[:, 0:1] - target.target[0],
            "pos_y": qt.held_pos[:, 1:2] - target.target[1],
            "pos_z": qt.held_pos[:, 2:3] - target.target[2],
            "upright": qt.held_zaxis[:, :2],
            "yaw": self._yaw(qt, target)[0],
            "ee_force": qt.tip_force - self.tip_weight,
            "rjl": np.cosh(qt.q - JOINT_MID) - 1.0,
            "rjv": qt.qd,
            "velocity_limit": np.sign(qt.qd) * np.maximum(0.0, np.abs(qt.qd) - self.speed_limits),
            "control": np.vstack([qt.controls, np.zeros((1, 7))]),
            "wall_clearance": wall_clearance,
            "approach_height": approach_height,
            "path": self._path(qt, target),
        }
        if target.repulsed:
            d = qt.objects_xy[:, list(target.repulsed), :] - target.target[:2]
            blocks["obstacle_repulsion"] = np.exp(-np.linalg.norm(d, axis=2))
        else:
            blocks["obstacle_repulsion"] = np.zeros((T + 1, 1))
        return blocks

    @staticmethod
    def _path(qt: TrajectoryQuantities, target: TaskTarget) -> np.ndarray:
        """(T+1, 5): the held object's centre and z axis (x, y) less the path's."""
        if target.path_positions is None:
            return np.zeros((qt.held_pos.shape[0], 5))
        return np.hstack([qt.held_pos - target.path_positions,
                          qt.held_zaxis[:, :2] - target.path_zaxis_xy])

    @staticmethod
    def _yaw(qt: TrajectoryQuantities, target: TaskTarget):
        """The yaw error in rad (from the held object's x axis to target.yaw_axis), and
        d r / d x_held (T+1, 3) for the sensor chain rule. An angle, not its sine: the sine's
        gradient vanishes at the 90 degree errors that matter most. Which of the box's two
        symmetric axes to aim for is the task's choice (PackingTask.choose_yaw_axis)."""
        n = qt.held_pos.shape[0]
        if target.yaw_axis is None or qt.held_xaxis is None:
            return np.zeros((n, 1)), np.zeros((n, 3))
        a, x = np.asarray(target.yaw_axis, float), qt.held_xaxis
        c = x[:, 0] * a[1] - x[:, 1] * a[0]  # cross product, z
        d = x[:, 0] * a[0] + x[:, 1] * a[1]  # dot product
        r = np.arctan2(c, d)
        norm2 = np.maximum(c * c + d * d, 1e-9)
        grad = np.zeros((n, 3))
        grad[:, 0] = (d * a[1] - c * a[0]) / norm2
        grad[:, 1] = (-d * a[0] - c * a[1]) / norm2
        return r[:, None], grad

    def total(self, quantities: TrajectoryQuantities, target: TaskTarget) -> float:
        return sum(self.breakdown(quantities, target).values())

    def breakdown(self, quantities: TrajectoryQuantities, target: TaskTarget) -> dict[str, float]:
        """The cost of each residual over the trajectory (what holds a stalled carton back)."""
        T = quantities.controls.shape[0]
        return self._costs(self.residuals(quantities, target),
                           self._weights_over_time(target, T), target)

    def _costs(self, blocks: dict[str, np.ndarray], weights: dict[str, np.ndarray],
               target: TaskTarget) -> dict[str, float]:
        costs = {}
        for name, r in blocks.items():
            w = weights[name]
            if name == "obstacle_repulsion" and target.repulsed:
                w = np.repeat(w, r.shape[1], axis=1)
            costs[name] = 0.5 * float(np.sum(w * (r / self.weights.scales[name]) ** 2))
        return costs

    def total_and_derivatives(self, quantities: TrajectoryQuantities, target: TaskTarget,
                              sensor_jac_x: dict[str, np.ndarray],
                              sensor_jac_u: dict[str, np.ndarray]):
        """The total cost (as total()), and its Gauss-Newton l_x (T+1, nx), l_u (T, nu),
        l_xx (T+1, nx, nx), l_uu (T, nu, nu), l_ux (T, nu, nx), from one evaluation of the
        residuals. sensor_jac_*: {"held_pos", "held_zaxis", "tip_force"} ->
        (T+1, 3, nx) and (T+1, 3, nu). The residuals read from sensors have dense Jacobian
        rows and go through batched products; the others (joint limits and velocities,
        controls, obstacle repulsion) touch one or two columns each and are added in place,
        which keeps their zeros out of the products (0.6-0.7x the time at nx = 44)."""
        T = quantities.controls.shape[0]
        wall = (self.walls.residual_and_jacobians(quantities.held_pos, quantities.held_zaxis)
                if self.walls is not None else None)
        approach = self._approach(quantities, target, jacobian=True)
        blocks = self.residuals(quantities, target, None if wall is None else wall[0],
                                None if approach is None else approach[0])
        weights = self._weights_over_time(target, T)
        scales = self.weights.scales
        rows_r, rows_jx, rows_ju, rows_w = [], [], [], []

        def add(name, r, jx, ju, w):
            scale = scales[name]
            rows_r.append(r / scale)
            rows_jx.append(jx / scale)
            rows_ju.append(ju / scale)
            rows_w.append(w)

        jp, jpu = sensor_jac_x["held_pos"], sensor_jac_u["held_pos"]
        for axis, name in enumerate(("pos_x", "pos_y", "pos_z")):
            add(name, blocks[name], jp[:, axis:axis + 1], jpu[:, axis:axis + 1], weights[name])
        add("upright", blocks["upright"], sensor_jac_x["held_zaxis"][:, :2],
            sensor_jac_u["held_zaxis"][:, :2], weights["upright"])
        if "held_xaxis" in sensor_jac_x:
            grad = self._yaw(quantities, target)[1]
            add("yaw", blocks["yaw"], np.einsum("tk,tkx->tx", grad, sensor_jac_x["held_xaxis"])
                [:, None], np.einsum("tk,tku->tu", grad, sensor_jac_u["held_xaxis"])[:, None],
                weights["yaw"])
        add("ee_force", blocks["ee_force"], sensor_jac_x["tip_force"],
            sensor_jac_u["tip_force"], weights["ee_force"])
        if wall is not None:
            r, dr_dpos, dr_dz = wall
            add("wall_clearance", r,
                dr_dpos @ jp + dr_dz @ sensor_jac_x["held_zaxis"],
                dr_dpos @ jpu + dr_dz @ sensor_jac_u["held_zaxis"], weights["wall_clearance"])
        if approach is not None:
            r, dr_dpos = approach
            add("approach_height", r, dr_dpos @ jp, dr_dpos @ jpu, weights["approach_height"])
        if target.path_positions is not None:
            jz, jzu = sensor_jac_x["held_zaxis"][:, :2], sensor_jac_u["held_zaxis"][:, :2]
            add("path", blocks["path"], np.concatenate([jp, jz], axis=1),
                np.concatenate([jpu, jzu], axis=1), weights["path"])

        r = np.concatenate(rows_r, axis=1)
        jx = np.concatenate(rows_jx, axis=1)
        ju = np.concatenate(rows_ju, axis=1)
        w = np.concatenate(rows_w, axis=1)
        wr = w * r
        wjx = w[:, :, None] * jx
        l_x = (wr[:, None, :] @ jx)[:, 0]
        l_u = (wr[:T, None, :] @ ju[:T])[:, 0]
        l_xx = np.matmul(jx.transpose(0, 2, 1), wjx)
        l_uu = np.matmul(ju[:T].transpose(0, 2, 1), w[:T, :, None] * ju[:T])
        l_ux = np.matmul(ju[:T].transpose(0, 2, 1), wjx[:T])

        # One-column residuals: the joint i's limit cost on q_i, its velocity on qd_i, the
        # control on u_i; d r / d column = coefficient.
        joints = np.arange(7)
        for name, columns, coefficient in (
                ("rjl", joints, np.sinh(quantities.q - JOINT_MID)),
                ("rjv", self.nq_r + joints, 1.0),
                ("velocity_limit", self.nq_r + joints,
                 (np.abs(quantities.qd) > self.speed_limits).astype(float))):
            w_s = weights[name] / scales[name] ** 2
            l_x[:, columns] += w_s * blocks[name] * coefficient
            l_xx[:, columns, columns] += w_s * coefficient * coefficient
        w_s = weights["control"][:T] / scales["control"] ** 2
        l_u += w_s * blocks["control"][:T]
        l_uu[:, joints, joints] += w_s
        if target.repulsed:  # each object's repulsion acts on its own x, y columns
            r = blocks["obstacle_repulsion"]
            w_s = weights["obstacle_repulsion"][:, 0] / scales["obstacle_repulsion"] ** 2
            for k, obj in enumerate(target.repulsed):
                d = quantities.objects_xy[:, obj, :] - target.target[:2]
                dist = np.maximum(np.linalg.norm(d, axis=1), 1e-6)
                j = -(r[:, k] / dist)[:, None] * d                     # (T+1, 2)
                col = self.object_offset + 3 * obj
                l_x[:, col:col + 2] += (w_s * r[:, k])[:, None] * j
                l_xx[:, col:col + 2, col:col + 2] += w_s[:, None, None] * j[:, :, None] * \
                    j[:, None, :]
        return sum(self._costs(blocks, weights, target).values()), (l_x, l_u, l_xx, l_uu, l_ux)
