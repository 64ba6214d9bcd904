"""The packing task's stages, as in the paper's "Task Stages".

PRE_PACK: reach the pack pose lifted by a clearance dz (G empty); a held object already lower
          over the same spot (PRE-PACK's weak z weight lets it sink on the way) goes on too.
INSERT: go for the pack pose with the obstacle repulsion of G; done when the held object
        reaches the container base (its height within base_tolerance of the pack pose's).
FINE_TUNE: refine towards the pack pose until within fine_tune_tolerance (3D); then DONE.

Beyond the paper, a goal may carry the pack pose's yaw: PRE-PACK then also ends only within
pre_pack_yaw_tolerance of it. And an INSERT that stalls (no lower by stall_progress for
stall_time) goes back to PRE-PACK, up to max_retries times: the carton lifts, lines up over the
pack pose within retry_tolerance and inserts again (a carton that caught a neighbour's rim
stayed on it until the time limit; more iterations per second of the MPC made that likelier).
A retry back up at the pre-pack height that stops getting closer to the pre-pack pose (by
stall_progress in stall_time) goes on within pre_pack_tolerance, the first PRE-PACK's: one
stood 1.9 cm off for 14 s, joint 7's limit cost balancing the pull of the pose. The first
PRE-PACK asks to come in from above the walls (TaskTarget.approach) until it, too, stops getting
closer sideways.

An INSERT may also follow an insertion path (InsertionPath: the held object's pose over time,
as an insertion search found it, tilted entries and sideways sweeps included): the target
then carries the path's poses over the horizon for the path residual, from a path time that
runs on only while the held object keeps within path_lag of it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from packitin_core.paths import InsertionPath
from packitin_mpc.costs import TaskTarget

PRE_PACK, INSERT, FINE_TUNE, DONE = "PRE_PACK", "INSERT", "FINE_TUNE", "DONE"


# rad of joint 7 from its midpoint that a yaw turn should not go beyond: the MPC's joint-limit
# cost (cosh) holds it short of 2 rad, and a carton that needed q7 = 2.0 stood 3.7 cm off its
# pre-pack pose, leaning 8 degrees to make up the yaw, until the time ran out.
Q7_TURN_LIMIT = 1.5


@dataclass(frozen=True)
class StageThresholds:
    clearance: float = 0.12             # m, dz of the pre-pack pose above the pack pose
    pre_pack_tolerance: float = 0.03    # m, x-y distance to the pre-pack pose, and height
                                        # above it, to go on
    base_tolerance: float = 0.015       # m, height above the pack pose that counts as the base
    fine_tune_tolerance: float = 0.015  # m, 3D distance to the pack pose that completes
    # rad: yaw error (modulo the box's half turn) that still ends PRE-PACK, when the goal has a
    # yaw. G comes from the planner's pose with its yaw: a carton turned by 90 degrees covers
    # a different footprint.
    pre_pack_yaw_tolerance: float = 0.2
    # Beyond the paper: an INSERT that gets no lower by stall_progress for stall_time s (the
    # carton resting on a neighbour's rim, or the MPC's model predicting it would) lifts back
    # to the pre-pack height (within pre_pack_tolerance below it), this time over the pack
    # pose to within retry_tolerance in x and y, and inserts again; at
    # most max_retries times a goal. 0 retries: the paper's behaviour.
    stall_time: float = 1.5
    stall_progress: float = 0.005
    retry_tolerance: float = 0.01
    max_retries: int = 3
    # m: the path time of an INSERT that follows a path waits while the held object is
    # further than this from the path's pose.
    path_lag: float = 0.02


class PackingTask:
    """Stage logic for one packing goal; `update` moves it on, `target` feeds the cost."""

    def __init__(self, pack_position: np.ndarray, repulsed: tuple[int, ...],
                 thresholds: StageThresholds = StageThresholds(), inside=None,
                 yaw_axis: np.ndarray | None = None, timestep: float = 0.006,
                 retries: int = 0, path: InsertionPath | None = None):
        """timestep: s per MPC model step (the unit of update's elapsed_steps).
        inside(p) -> bool: whether a held-object position is over the container's floor;
        reaching the pack height anywhere else is not reaching the base.
        retries: stalls of an earlier goal this one replaces (a new placement after a stall):
        it starts as their retry, lifting to its pre-pack pose first, and counts on from
        them towards max_retries. path: an insertion path each INSERT follows."""
        self.inside = inside or (lambda p: True)
        self.pack_position = np.asarray(pack_position, float)
        self.repulsed = tuple(repulsed)
        self.thresholds = thresholds
        self.yaw_axis = None if yaw_axis is None else np.asarray(yaw_axis, float)
        self._yaw_chosen = False
        self.timestep = timestep
        self.stage = PRE_PACK
        self.insert_steps = 0  # MPC model steps spent in INSERT (drives the OR decay)
        self.retries = retries  # INSERTs that stalled and went back to the pre-pack pose
        self.stalls = 0         # ... of them this task's own
        self._lowest = np.inf  # the lowest held height of this INSERT ...
        self._stalled_steps = 0  # ... and the steps since it last got stall_progress lower
        self._closest = np.inf  # a PRE-PACK's closest x-y distance to the pre-pack pose ...
        self._lining_up_steps = 0  # ... and the steps since it last got stall_progress closer
        # The first PRE-PACK comes in from above the walls (the approach_height residual) until
        # it stops getting closer sideways: then it may come down beside the pre-pack pose, as
        # a retry that stopped getting closer goes on (the arm's joint-limit cost held one
        # carton 1.8 cm beside it, above the walls).
        self.approach = retries == 0
        self.path = path
        self.path_time = 0.0  # s along the path of this INSERT

    @property
    def pre_pack_position(self) -> np.ndarray:
        return self.pack_position + np.array([0.0, 0.0, self.thresholds.clearance])

    def distance(self, held_position: np.ndarray) -> float:
        return float(np.linalg.norm(np.asarray(held_position) - self.pack_position))

    def yaw_error(self, held_xaxis: np.ndarray | None) -> float:
        """|yaw error| in rad modulo a half turn (0 without a goal yaw or an axis)."""
        if self.yaw_axis is None or held_xaxis is None:
            return 0.0
        x, a = np.asarray(held_xaxis, float), self.yaw_axis
        angle = abs(np.arctan2(x[0] * a[1] - x[1] * a[0], x[0] * a[0] + x[1] * a[1]))
        return float(min(angle, np.pi - angle))

    def choose_yaw_axis(self, held_xaxis: np.ndarray, q7: float) -> None:
        """Aim for the goal's x axis or its opposite (the box looks the same), once: the
        smaller turn, unless it takes joint 7 (which turns the held object about the
        downward tool axis, yaw = -q7 + const) beyond Q7_TURN_LIMIT of its midpoint. Deciding
        once keeps a goal 90 degrees off from switching direction from cycle to cycle."""
        if self.yaw_axis is None or self._yaw_chosen:
            return
        self._yaw_chosen = True
        x = np.asarray(held_xaxis, float)
        best = None
        for a in (self.yaw_axis, -self.yaw_axis):
            turn = float(np.arctan2(x[0] * a[1] - x[1] * a[0], x[0] * a[0] + x[1] * a[1]))
            cost = abs(turn) + 2.0 * max(0.0, abs(q7 - turn) - Q7_TURN_LIMIT)
            if best is None or cost < best[0]:
                best = (cost, a)
        self.yaw_axis = best[1].copy()

    def update(self, held_position: np.ndarray, elapsed_steps: int = 0,
               held_xaxis: np.ndarray | None = None) -> str:
        """Advance the stage from the held object's position (and x axis); returns the
        stage."""
        p = np.asarray(held_position, float)
        th = self.thresholds
        offset = p - self.pre_pack_position
        sideways = np.hypot(offset[0], offset[1])
        retrying = self.retries > 0
        tolerance = th.retry_tolerance if retrying else th.pre_pack_tolerance
        # Within the tolerance of the pre-pack pose, or below it over the same spot: on
        # generated scenes the carton sank below the pre-pack height on its way (PRE-PACK's
        # z weight is 0.1), reached the pack pose itself and stayed in PRE-PACK to time out.
        # A retry comes from below: it must be back up near the pre-pack height.
        height_ok = offset[2] > -th.pre_pack_tolerance if retrying \
            else offset[2] < th.pre_pack_tolerance
        at_base = p[2] - self.pack_position[2] < th.base_tolerance and self.inside(p)
        if self.stage == PRE_PACK and (retrying or self.approach):
            if retrying and not height_ok:  # still on its way up: lining up has not begun
                self._closest, self._lining_up_steps = np.inf, 0
            elif sideways < self._closest - th.stall_progress:
                self._closest, self._lining_up_steps = sideways, 0
            else:
                self._lining_up_steps += max(0, int(elapsed_steps))
            if self._lining_up_steps * self.timestep >= th.stall_time:
                if retrying:
                    tolerance = th.pre_pack_tolerance  # no closer: the first PRE-PACK's will do
                else:
                    self.approach = False
        if self.stage == PRE_PACK and retrying and at_base and sideways < th.pre_pack_tolerance:
            self.stage = FINE_TUNE  # the carton came loose on its way up and went down
        elif self.stage == PRE_PACK and sideways < tolerance \
                and height_ok and self.yaw_error(held_xaxis) < th.pre_pack_yaw_tolerance:
            self.stage = INSERT
            self._lowest, self._stalled_steps = p[2], 0
            self.path_time = 0.0
        elif self.stage == INSERT:
            steps = max(0, int(elapsed_steps))
            self.insert_steps += steps
            if self.path is not None and np.linalg.norm(
                    self.path.at([self.path_time])[0][0] - p) < th.path_lag:
                self.path_time = min(self.path.duration, self.path_time + steps * self.timestep)
            if at_base:
                self.stage = FINE_TUNE
            elif p[2] < self._lowest - th.stall_progress:
                self._lowest, self._stalled_steps = p[2], 0
            else:
                self._stalled_steps += steps
                if self._stalled_steps * self.timestep >= th.stall_time \
                        and self.retries < th.max_retries:
                    self.retries += 1
                    self.stalls += 1
                    self.stage = PRE_PACK
                    self._closest, self._lining_up_steps = np.inf, 0
        if self.stage == FINE_TUNE and self.distance(p) < th.fine_tune_tolerance:
            self.stage = DONE
        return self.stage

    def target(self, horizon: int = 0) -> TaskTarget:
        """What the cost asks for now; an INSERT with a path carries its poses over the
        horizon + 1 steps from the path time (none for horizon 0)."""
        if self.stage == PRE_PACK:
            # The first way in comes from above the walls; a retry lifts among the objects.
            return TaskTarget(PRE_PACK, self.pre_pack_position, yaw_axis=self.yaw_axis,
                              approach=self.approach and self.retries == 0)
        if self.stage == INSERT:
            positions = zaxis_xy = None
            if self.path is not None and horizon > 0:
                positions, zaxis_xy = self.path.at(
                    self.path_time + self.timestep * np.arange(horizon + 1))
            return TaskTarget(INSERT, self.pack_position, self.repulsed, self.insert_steps,
                              yaw_axis=self.yaw_axis, retries=self.retries,
                              path_positions=positions, path_zaxis_xy=zaxis_xy)
        return TaskTarget(FINE_TUNE, self.pack_position, yaw_axis=self.yaw_axis)
