"""iLQR over MuJoCo with finite-difference derivatives, built for contact-rich MPC.

The optimiser state is reduced to what is stable under finite differences (the resting
objects' angular degrees of freedom make A explosive at eps 1e-6): the arm's joints and the
container objects' positions, with their velocities (x = [q_arm, p_objects, qd_arm,
v_objects]); the objects' rotational degrees of freedom are simulated but left out of the
optimiser state. Per iteration:

1. the nominal controls are rolled out from the current state, from knot to knot;
2. dynamics and sensor derivatives come from mjd_transitionFD at every k-th step (the paper's
   set-interval derivative skipping) on a thread pool, linearly interpolated in between; the
   pool starts on each knot as soon as the nominal rollout has reached it; each knot is
   differenced on a model of the robot and only the objects it touches there (the same
   derivatives: the others are outside the robot's constraint island);
3. a backward pass with Levenberg-Marquardt regularisation on Q_uu, over the arm and the
   objects the robot touches at some knot (the others are decoupled: the same gains);
4. a line search over step sizes whose candidate controls follow the linearised feedback
   (u = u + a k + K dx, dx propagated by the interpolated A, B), rolled out one candidate per
   worker at a time from the largest step down; the best strictly better candidate of the
   first round that has one is accepted, otherwise the regulariser grows.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import mujoco
import numpy as np
from mujoco import rollout

from packitin_core import panda
from packitin_core.world import HELD_POS_SENSOR, HELD_ZAXIS_SENSOR, World
from packitin_mpc.costs import (
    ApproachHeight,
    TaskCost,
    TaskTarget,
    TrajectoryQuantities,
    WallClearance,
    Weights,
)

try:  # numpy's inverse without its Python wrapper: 3 us instead of 9 for Q_uu (7 x 7), per step
    from numpy.linalg._umath_linalg import inv as _inverse_gufunc

    def _inverse(a: np.ndarray) -> np.ndarray:
        return _inverse_gufunc(a, signature="d->d")
except ImportError:  # a numpy without it: the public one
    _inverse = np.linalg.inv

FULL_STATE = mujoco.mjtState.mjSTATE_FULLPHYSICS
ALPHAS = (1.0, 0.4, 0.12, 0.03)
HELD_XAXIS_SENSOR = "held_xaxis"


def wall_clearance(world: World) -> WallClearance:
    """The housing's room in this world's container (the tool above the held object's top)."""
    container = world.scene.container
    return WallClearance(
        centre=np.asarray(container.pos, float), rotation=container.rotation,
        half_extent=0.5 * np.array([container.width, container.length]),
        wall_height=float(container.wall_height),
        housing_radius=panda.PUMP_HOUSING_RADIUS,
        housing_offset=0.5 * world.scene.object_to_pack_spec.height + panda.PUMP_NOZZLE_LENGTH,
        housing_length=panda.PUMP_HOUSING_LENGTH)


APPROACH_MARGIN = 0.01  # m, the held object's bottom above the walls' top on its way in


def approach_height(world: World) -> ApproachHeight:
    """PRE-PACK's way in over this world's container walls, for its held object."""
    container = world.scene.container
    walls_top = float(container.container_to_world(np.array([0.0, 0.0, container.wall_height]))[2])
    return ApproachHeight(floor=walls_top + 0.5 * world.scene.object_to_pack_spec.height
                          + APPROACH_MARGIN)


def add_yaw_sensor(world: World) -> None:
    """Give a nominal world a sensor of the held object's x axis (the yaw residual), in place:
    the world model's task sensors have only its position and z axis. Sensors go last in the
    model, so no other index changes; the world gets a new model and data."""
    m = world.model
    if world.held_body < 0 or mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR,
                                                HELD_XAXIS_SENSOR) >= 0:
        return
    world.spec.add_sensor(name=HELD_XAXIS_SENSOR, type=mujoco.mjtSensor.mjSENS_FRAMEXAXIS,
                          objtype=mujoco.mjtObj.mjOBJ_XBODY, objname=world.held_name)
    geom_quat = m.geom_quat.copy()  # measured object orientations set on the old model
    world.model = world.spec.compile()
    world.model.geom_quat[:] = geom_quat
    world.data = mujoco.MjData(world.model)
    world.reset()


@dataclass
class IterationStats:
    cost: float                # cost of the accepted (or kept) trajectory
    cost_reduction: float
    step_size: float           # accepted alpha, 0 when nothing was accepted
    regularization: float
    derivative_time: float     # the nominal rollout and the derivatives along it (overlapped)
    backward_time: float       # cost derivatives and the backward pass
    rollout_time: float        # the line search
    total_time: float
    contact_knots: int = 0     # derivative knots where the robot touches an object


class ILQR:
    def __init__(self, world: World, weights: Weights, horizon: int = 100,
                 derivative_interval: int = 20, threads: int = 2, fd_eps: float = 1e-6):
        if world.options.held_mode != "rigid" or not world.options.task_sensors:
            raise ValueError("the optimiser needs a nominal world (rigid pump, task sensors)")
        add_yaw_sensor(world)
        self.world, self.model = world, world.model
        m = self.model
        self.T = int(horizon)
        self.interval = max(1, int(derivative_interval))
        self.eps = fd_eps
        self.nu = m.nu
        self.nstate = mujoco.mj_stateSize(m, FULL_STATE)
        positions = list(world.arm_dof) + [int(d) + i for d in world.object_dof
                                           for i in range(3)]
        self.reduced = np.concatenate([positions, m.nv + np.array(positions, dtype=int)])
        self.nx = self.reduced.size
        n_arm = self._n_arm = len(world.arm_dof)
        half = self.nx // 2
        self._arm_rows = np.r_[0:n_arm, half:half + n_arm]  # arm q and qd in the reduced state
        self._robot_bodies = {b for b in range(1, m.nbody)
                              if m.body(b).name in world.robot_body_names
                              or b == world.held_body}
        self._object_body_index = {int(b): i for i, b in enumerate(world.object_bodies)}
        # Layout of a full-physics state: time, qpos, qvel, act, ...
        self._qpos = slice(1, 1 + m.nq)
        self._qvel = slice(1 + m.nq, 1 + m.nq + m.nv)
        self.sensor = {name: slice(int(m.sensor(name).adr[0]), int(m.sensor(name).adr[0]) + 3)
                       for name in (HELD_POS_SENSOR, HELD_ZAXIS_SENSOR, panda.TIP_FORCE_SENSOR,
                                    HELD_XAXIS_SENSOR)}
        held_mass = float(m.body_subtreemass[world.held_body])
        # At rest with the tool pointing down, the tip sensor reads the held object's weight
        # along the tool axis: remove it so EE FORCE penalises contact forces only.
        self.cost = TaskCost(weights, np.array([0.0, 0.0, -held_mass * 9.81]), self.nx,
                             walls=wall_clearance(world), approach=approach_height(world))
        self.u_low, self.u_high = m.actuator_ctrlrange[:, 0].copy(), m.actuator_ctrlrange[:, 1]

        # Knots every `interval` steps and at T; the last span interpolates towards the
        # derivatives at T (computed there for the sensors' C, D in any case).
        self._knots = sorted(set(range(0, self.T, self.interval)) | {self.T})
        self._over_controls = Interpolation(self._knots, self.T)     # A, B: steps 0..T-1
        self._over_states = Interpolation(self._knots, self.T + 1)   # C, D: steps 0..T

        # Models of the robot with only the objects it touches (by contact, directly or through
        # other objects), built when first needed, for the knots' finite differences.
        self._part_worlds: dict[tuple[int, ...], tuple[World, list[mujoco.MjData]]] = {}
        self._part_lock = threading.Lock()

        self.threads = max(1, int(threads))
        self._datas = [mujoco.MjData(m) for _ in range(self.threads)]
        self._pool = ThreadPoolExecutor(self.threads) if self.threads > 1 else None
        # One single-threaded Rollout per worker, fed from the pool: for the line search's few
        # candidates this measured 1.4x faster than one Rollout with its own threads.
        self._rollouts = [rollout.Rollout(nthread=0) for _ in range(self.threads)]
        self._rollout_datas = [mujoco.MjData(m) for _ in range(self.threads)]
        self._scratch = mujoco.MjData(m)

        self.U = np.zeros((self.T, self.nu))
        self.X = np.zeros((self.T + 1, self.nstate))
        self.S = np.zeros((self.T + 1, m.nsensordata))
        self._warmstarts = np.zeros((self.T + 1, m.nv))  # the nominal rollout's, per step
        self.K = np.zeros((self.T, self.nu, self.nx))
        self.regularization = 1e-3
        self.current_cost = np.inf
        self._contact_knots = 0
        self._coupled = np.arange(self.nx)  # reduced-state rows the backward pass needs
        self._backward_buffers: dict[int, tuple[np.ndarray, ...]] = {}

    # ---- interface -------------------------------------------------------------------------
    def reset_controls(self) -> None:
        self.U[:] = 0.0

    def shift(self, steps: int) -> None:
        """Warm start after time moved on by `steps` model steps."""
        if steps <= 0:
            return
        if steps >= self.T:
            self.U[:] = 0.0
            return
        self.U[:-steps] = self.U[steps:]
        self.U[-steps:] = 0.0

    def predict(self, x0: np.ndarray, steps: int) -> np.ndarray:
        """The state `steps` model steps after x0 under the first `steps` warm-start controls
        (where the plan now running takes the robot meanwhile)."""
        steps = min(int(steps), self.T)
        if steps <= 0:
            return x0
        d = self._rollout_datas[0]
        states = np.empty((1, steps, x0.shape[0]))
        sensors = np.empty((1, steps, self.model.nsensordata))
        self._rollouts[0].rollout([self.model], [d], x0[None, :], self.U[None, :steps],
                                  skip_checks=True, nstep=steps, state=states,
                                  sensordata=sensors,
                                  initial_warmstart=np.zeros((1, self.model.nv)))
        return states[0, -1].copy()

    def full_state(self, data: mujoco.MjData) -> np.ndarray:
        state = np.zeros(self.nstate)
        mujoco.mj_getState(self.model, data, state, FULL_STATE)
        return state

    def iterate(self, x0: np.ndarray, target: TaskTarget) -> IterationStats:
        """One iLQR iteration from full state x0; the result is in U (and X, S)."""
        start = time.perf_counter()
        self.X[0] = x0
        A, B, Cx, Cu = self._nominal_and_derivatives()
        derivative_time = time.perf_counter() - start
        t0 = time.perf_counter()
        cost_before, cost_derivatives = self._cost_derivatives(
            self._quantities(self.X, self.S, self.U), target, Cx, Cu)
        k, K = self._backward_coupled(A, B, *cost_derivatives)
        self.K = K
        backward_time = time.perf_counter() - t0

        t0 = time.perf_counter()
        accepted_alpha, best_cost = self._line_search(x0, k, K, A, B, target, cost_before)
        rollout_time = time.perf_counter() - t0
        self.current_cost = best_cost
        return IterationStats(best_cost, cost_before - best_cost, accepted_alpha,
                              self.regularization, derivative_time, backward_time, rollout_time,
                              time.perf_counter() - start, self._contact_knots)

    def held_position(self, t: int = 0) -> np.ndarray:
        return self.S[t, self.sensor[HELD_POS_SENSOR]].copy()

    def planned_arm(self) -> tuple[np.ndarray, np.ndarray]:
        """Planned arm positions and velocities (T+1, 7)."""
        qpos = self.X[:, self._qpos][:, self.world.arm_qpos]
        qvel = self.X[:, self._qvel][:, self.world.arm_dof]
        return qpos, qvel

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()
        for r in self._rollouts:
            r.close()

    # ---- pieces ------------------------------------------------------------------------------
    def _run_rollouts(self, x0: np.ndarray, controls: np.ndarray):
        """Batched open-loop rollouts: controls (n, T, nu) -> states (n, T, nstate), sensors.
        The candidates are split over the workers; the calling thread runs the first share."""
        shares = [s for s in np.array_split(np.arange(controls.shape[0]), self.threads) if s.size]

        def run(w: int):
            return self._rollouts[w].rollout(
                self.model, [self._rollout_datas[w]], x0[None, :], controls[shares[w]],
                initial_warmstart=np.zeros((1, self.model.nv)))

        jobs = [self._pool.submit(run, w) for w in range(1, len(shares))]
        results = [run(0)] + [job.result() for job in jobs]
        if len(results) == 1:
            return results[0]
        return (np.concatenate([r[0] for r in results]), np.concatenate([r[1] for r in results]))

    def _terminal_sensors(self, x: np.ndarray) -> np.ndarray:
        d = self._scratch
        mujoco.mj_setState(self.model, d, x, FULL_STATE)
        mujoco.mj_forward(self.model, d)
        return d.sensordata.copy()

    def _rollout_nominal(self, on_step=None) -> None:
        """X, S and the solver warm starts of the nominal controls from X[0]: mujoco.rollout
        from knot to knot (the warm starts are needed there only), straight into X and S;
        on_step(t) after each knot's state X[t]. The same steps as one rollout, without a
        Python loop's overhead per step."""
        m, d = self.model, self._rollout_datas[0]
        run = self._rollouts[0].rollout
        self._warmstarts[0] = 0.0
        for lo, hi in zip(self._knots[:-1], self._knots[1:], strict=True):
            run([m], [d], self.X[lo:lo + 1], self.U[None, lo:hi], skip_checks=True,
                nstep=hi - lo, initial_warmstart=self._warmstarts[lo:lo + 1],
                state=self.X[None, lo + 1:hi + 1], sensordata=self.S[None, lo:hi])
            self._warmstarts[hi] = d.qacc_warmstart
            if on_step is not None:
                on_step(hi)
        self.S[-1] = self._terminal_sensors(self.X[-1])

    def cost_breakdown(self, target: TaskTarget) -> dict[str, float]:
        """Each residual's cost along the current trajectory."""
        return self.cost.breakdown(self._quantities(self.X, self.S, self.U), target)

    def _quantities(self, X, S, U) -> TrajectoryQuantities:
        w = self.world
        qpos = X[:, self._qpos]
        qvel = X[:, self._qvel]
        objects = qpos[:, w.object_qpos[:, None] + np.arange(2)] if w.object_qpos.size else \
            np.zeros((X.shape[0], 0, 2))
        return TrajectoryQuantities(
            held_pos=S[:, self.sensor[HELD_POS_SENSOR]],
            held_zaxis=S[:, self.sensor[HELD_ZAXIS_SENSOR]],
            tip_force=S[:, self.sensor[panda.TIP_FORCE_SENSOR]],
            q=qpos[:, w.arm_qpos], qd=qvel[:, w.arm_dof], objects_xy=objects, controls=U,
            held_xaxis=S[:, self.sensor[HELD_XAXIS_SENSOR]])

    def _cost_derivatives(self, quantities: TrajectoryQuantities, target: TaskTarget, Cx, Cu):
        """The cost, and l_x, l_u, l_xx, l_uu, l_ux along the nominal trajectory, through the
        sensors' C, D."""
        keys = (("held_pos", HELD_POS_SENSOR), ("held_zaxis", HELD_ZAXIS_SENSOR),
                ("tip_force", panda.TIP_FORCE_SENSOR), ("held_xaxis", HELD_XAXIS_SENSOR))
        jac_x = {key: Cx[:, self.sensor[name]] for key, name in keys}
        jac_u = {key: Cu[:, self.sensor[name]] for key, name in keys}
        return self.cost.total_and_derivatives(quantities, target, jac_x, jac_u)

    def _fd_at(self, t: int, worker: int):
        """A, B (reduced state) and C, D (sensors) at step t, forward differences, and the
        objects the robot touches there (directly or through other objects)."""
        m, d = self.model, self._datas[worker]
        mujoco.mj_setState(m, d, self.X[t], FULL_STATE)
        d.ctrl[:] = self.U[min(t, self.T - 1)]
        # The solver starts where the nominal rollout's did at this step: the nominal step is
        # reproduced, and the result does not depend on which worker computed what before.
        d.qacc_warmstart[:] = self._warmstarts[t]
        mujoco.mj_forward(m, d)  # contacts of this state, for _quasi_static below
        untouched = self._untouched_objects(d)
        touched = tuple(i for i in range(len(self._object_body_index)) if i not in untouched)
        A_r, B_r, C_r, D = self._fd_touched_part(d, worker, touched)
        self._quasi_static(A_r, B_r, untouched)
        return A_r, B_r, C_r, D, touched

    def _part_world(self, touched: tuple[int, ...], worker: int):
        with self._part_lock:
            if touched not in self._part_worlds:
                scene = self.world.scene
                names = {self.world.object_names[i] for i in touched}
                part_scene = dataclasses.replace(scene, placed_objects=[
                    p for p in scene.placed_objects if p.name in names])
                part = World(part_scene, dataclasses.replace(self.world.options, mismatch=None))
                add_yaw_sensor(part)
                if part.model.nsensordata != self.model.nsensordata:
                    raise ValueError("a part model must have the same sensors")
                datas = [mujoco.MjData(part.model) for _ in range(self.threads)]
                self._part_worlds[touched] = (part, datas)
                self._sync_orientations(touched, part)
            part, datas = self._part_worlds[touched]
        return part, datas[worker]

    def _sync_orientations(self, touched: tuple[int, ...], part: World) -> None:
        """The objects' measured orientations (slide-joint models keep them in geom_quat)."""
        for j, i in enumerate(touched):
            part.model.geom_quat[part.object_geoms[j]] = self.model.geom_quat[
                self.world.object_geoms[i]]

    def _fd_touched_part(self, d: mujoco.MjData, worker: int, touched: tuple[int, ...]):
        """Finite differences on the model of the robot and the touched objects only. The
        others are not in the robot's constraint island: nothing in it depends on them, and
        leaving them out takes their columns and contacts off every perturbed step (0.11 ms
        instead of 2 ms with no object touched). Measured against the whole scene's: equal
        bit for bit in free motion, to a few 1e-9 in contact; where the held object grazes a
        wall the whole scene's solve also couples the arm's rows to resting objects' positions
        (entries of thousands, noise of the shared solver), which these do not have."""
        w = self.world
        part, pd = self._part_world(touched, worker)
        pm = part.model
        pd.time = d.time
        pd.qpos[part.arm_qpos] = d.qpos[w.arm_qpos]
        pd.qvel[part.arm_dof] = d.qvel[w.arm_dof]
        pd.ctrl[:] = d.ctrl
        pd.qacc_warmstart[part.arm_dof] = d.qacc_warmstart[w.arm_dof]
        nq_object = 7 if w.options.object_joints == "free" else 3
        nv_object = 6 if w.options.object_joints == "free" else 3
        part_columns, columns = list(part.arm_dof), list(range(self._n_arm))
        for j, i in enumerate(touched):
            qa, pa = int(w.object_qpos[i]), int(part.object_qpos[j])
            pd.qpos[pa:pa + nq_object] = d.qpos[qa:qa + nq_object]
            va, pva = int(w.object_dof[i]), int(part.object_dof[j])
            pd.qvel[pva:pva + nv_object] = d.qvel[va:va + nv_object]
            pd.qacc_warmstart[pva:pva + nv_object] = d.qacc_warmstart[va:va + nv_object]
            part_columns += [pva, pva + 1, pva + 2]
            columns += [self._n_arm + 3 * i + k for k in range(3)]
        n = 2 * pm.nv
        A = np.zeros((n, n))
        B = np.zeros((n, self.nu))
        C = np.zeros((pm.nsensordata, n))
        D = np.zeros((pm.nsensordata, self.nu))
        mujoco.mjd_transitionFD(pm, pd, self.eps, False, A, B, C, D)
        half = self.nx // 2
        part_r = np.r_[part_columns, pm.nv + np.array(part_columns)]
        r = np.r_[columns, half + np.array(columns)]
        A_r = np.zeros((self.nx, self.nx))
        B_r = np.zeros((self.nx, self.nu))
        C_r = np.zeros((pm.nsensordata, self.nx))
        A_r[np.ix_(r, r)] = A[np.ix_(part_r, part_r)]
        B_r[r] = B[part_r]
        C_r[:, r] = C[:, part_r]
        return A_r, B_r, C_r, D

    def _untouched_objects(self, d: mujoco.MjData) -> list[int]:
        """Objects that neither the robot nor, through other objects, its pushes reach."""
        touched_bodies = set(self._robot_bodies)
        geom_body = self.model.geom_bodyid
        pairs = [(int(geom_body[g1]), int(geom_body[g2]))
                 for g1, g2 in zip(d.contact.geom1[:d.ncon], d.contact.geom2[:d.ncon],
                                   strict=True)]
        grew = True
        while grew:  # contact graph closure from the robot, through movable objects
            grew = False
            for a, b in pairs:
                if (a in touched_bodies) != (b in touched_bodies):
                    other = b if a in touched_bodies else a
                    if other in self._object_body_index:
                        touched_bodies.add(other)
                        grew = True
        return [i for body, i in self._object_body_index.items() if body not in touched_bodies]

    def _quasi_static(self, A: np.ndarray, B: np.ndarray, objects: list[int]) -> None:
        """Replace the finite-difference rows of resting, untouched objects by 'stays put':
        at eps 1e-6 their rows are dominated by the contact solver's stiction (entries of
        several hundred that change from step to step), which no push of the robot causes."""
        half, dt = self.nx // 2, self.model.opt.timestep
        for i in objects:
            cols = self._n_arm + 3 * i + np.arange(3)
            for rows in (cols, half + cols):
                A[rows, :] = 0.0
                B[rows, :] = 0.0
            A[cols, cols] = 1.0
            A[cols, half + cols] = dt
            A[half + cols, half + cols] = 0.0  # a resting object's velocity dies out

    def _nominal_and_derivatives(self):
        """The nominal rollout, and A, B for t < T and C (sensor/state), D (sensor/control) for
        t <= T from the knots, interpolated. The pool's workers take the knots in order and
        start each as soon as the rollout has passed it (mjd_transitionFD and mj_step release
        the GIL); the calling thread joins them when its rollout is done."""
        knots, T = self._knots, self.T
        knot_steps = set(knots)
        for touched, (part, _) in self._part_worlds.items():  # before any worker uses them
            self._sync_orientations(touched, part)
        results = [None] * len(knots)
        progress = {"reached": 0, "next": 0, "stopped": False}
        changed = threading.Condition()

        def take_knots(worker: int) -> None:
            while True:
                with changed:
                    i = progress["next"]
                    if i >= len(knots):
                        return
                    progress["next"] = i + 1
                    while progress["reached"] < knots[i] and not progress["stopped"]:
                        changed.wait()
                    if progress["stopped"]:
                        return
                results[i] = self._fd_at(knots[i], worker)

        def reached(step: int) -> None:
            if step in knot_steps:
                with changed:
                    progress["reached"] = step
                    changed.notify_all()

        helpers = [self._pool.submit(take_knots, w) for w in range(1, self.threads)] \
            if self._pool is not None else []
        done = False
        try:
            self._rollout_nominal(reached if helpers else None)
            with changed:
                progress["reached"] = T
            take_knots(0)
            done = True
        finally:
            if not done:  # a failure on this thread must not leave the helpers waiting
                with changed:
                    progress["stopped"] = True
                    changed.notify_all()
            for helper in helpers:
                helper.result()
        A = self._over_controls([r[0] for r in results])
        B = self._over_controls([r[1] for r in results])
        C = self._over_states([r[2] for r in results])
        D = self._over_states([r[3] for r in results])
        self._contact_knots = sum(bool(r[4]) for r in results)
        coupled = sorted({i for r in results for i in r[4]})
        positions = np.r_[np.arange(self._n_arm),
                          [self._n_arm + 3 * i + k for i in coupled for k in range(3)]]
        self._coupled = np.r_[positions, self.nx // 2 + positions].astype(int)
        return A, B, C, D

    def _backward_coupled(self, A, B, l_x, l_u, l_xx, l_uu, l_ux):
        """The backward pass over the arm and the objects the robot touches at some knot. An
        object touched at no knot is decoupled from everything the controls act on: its rows
        of A are "stays put" (_quasi_static), its columns in the other rows, its rows of B and
        its sensor columns are zero (the knots' part models leave it out), and its only cost,
        obstacle repulsion, is on its own position. Its block of the value function therefore
        never reaches Q_u, Q_uu or Q_ux: leaving it out gives the same gains (its columns of K
        are zero). In free motion that is 14 state rows instead of 44 (the backward pass 1.3x
        faster); in a packed container a push usually reaches every object through their
        contacts, and all 44 stay."""
        keep = self._coupled
        if keep.size == self.nx:
            return self._backward(A, B, l_x, l_u, l_xx, l_uu, l_ux)
        rows, cols = keep[:, None], keep[None, :]
        k, K_kept = self._backward(A[:, rows, cols], B[:, keep], l_x[:, keep], l_u,
                                   l_xx[:, rows, cols], l_uu, l_ux[:, :, keep])
        K = np.zeros((self.T, self.nu, self.nx))
        K[:, :, keep] = K_kept
        return k, K

    def _backward(self, A, B, l_x, l_u, l_xx, l_uu, l_ux):
        """Gains k, K of the regularised Gauss-Newton backward pass over z = (x, u). With
        F = [A B], one product F^T [V_x | V_xx F] gives Q_z and Q_zz together; with
        G = (Q_uu + rI)^-1 [Q_u | Q_ux] (so k, K = -G), the value function's update is
        G_x^T (Q_uu G - 2 [Q_u | Q_ux]) for V_x and V_xx at once. The recursion is bound by
        numpy's per-call overhead at these sizes (44 x 51), so fewer, larger calls is what
        counts: 0.85x the time of the separate products."""
        T, nx, nu = self.T, A.shape[1], self.nu
        nz = nx + nu
        # Buffers kept per state size: fresh arrays of these sizes (MBs) cost page faults.
        if nx not in self._backward_buffers:
            self._backward_buffers[nx] = (
                np.zeros((T, nx, nz)), np.zeros((T, nz, 1 + nz)), np.zeros((T, nu, 1 + nx)),
                np.zeros((nx, 1 + nz)), np.zeros((nx, nx)))
        F, l_all, gains, value_times_F, symmetric = self._backward_buffers[nx]
        F[:, :, :nx], F[:, :, nx:] = A, B                            # F = [A B]
        # [l_z | l_zz] per step: the cost's gradient and Hessian over z in one block (its
        # x-u block stays zero: the recursion reads Q's u rows and its x rows' [Q_x | Q_xx]).
        l_all[:, :nx, 0], l_all[:, nx:, 0] = l_x[:T], l_u
        l_all[:, :nx, 1:nx + 1] = l_xx[:T]
        l_all[:, nx:, 1:nx + 1] = l_ux
        l_all[:, nx:, nx + 1:] = l_uu
        factor = np.empty((nu, nu))
        while True:
            V_x, V_xx = l_x[T].copy(), l_xx[T].copy()
            r = self.regularization
            regularization = r * np.eye(nu)
            ok = True
            for t in range(T - 1, -1, -1):
                value_times_F[:, 0] = V_x
                np.matmul(V_xx, F[t], out=value_times_F[:, 1:])
                Q = F[t].T @ value_times_F  # [Q_z | Q_zz]; BLAS reads F[t] transposed
                Q += l_all[t]
                Q_uu = Q[nx:, nx + 1:]
                Q_uu_reg = Q_uu + regularization
                factor[:] = Q_uu_reg
                # Positive definite, or more regularisation (a pivot under 1e-12 is singular).
                if mujoco.mju_cholFactor(factor, 1e-12) < nu:
                    ok = False
                    break
                Q_u_ux = Q[nx:, :nx + 1]
                G = gains[t]
                np.matmul(_inverse(Q_uu_reg), Q_u_ux, out=G)  # Q_uu_reg is positive definite
                # Q_uu G - 2 [Q_u | Q_ux] = -([Q_u | Q_ux] + r G), as (Q_uu + rI) G = [Q_u | Q_ux].
                M = r * G
                M += Q_u_ux
                V = Q[:nx, :nx + 1] - G[:, 1:].T @ M
                V_x = V[:, 0]
                # Symmetric to rounding: kept so (the asymmetry grows through stiff A otherwise).
                V_xx = np.add(V[:, 1:], V[:, 1:].T, out=symmetric)
                V_xx *= 0.5
            # Non-finite values propagate to the first step's value function: one check.
            if ok and np.all(np.isfinite(V_x)) and np.all(np.isfinite(V_xx)):
                return -gains[:, :, 0], -gains[:, :, 1:]  # new arrays: the buffer is reused
            self.regularization = min(1e8, max(1e-6, self.regularization * 10.0))
            if self.regularization >= 1e8:
                return np.zeros((T, nu)), np.zeros((T, nu, nx))

    def _line_search(self, x0, k, K, A, B, target, cost_before):
        n = len(ALPHAS)
        alphas = np.array(ALPHAS)
        # Feedback acts on the arm's own deviation only, propagated by the arm block of the
        # linearisation: the objects' rows of A are stiff wherever they rest in contact
        # (entries of several hundred at eps 1e-6), and feeding their predicted deviations
        # back would saturate the torques.
        arm, na = self._arm_rows, self._arm_rows.size
        K_arm_T = K[:, :, arm].transpose(0, 2, 1)                 # (T, arm, nu)
        AB_arm_T = np.empty((self.T, na + self.nu, na))           # [A_arm B_arm]^T
        AB_arm_T[:, :na] = A[:, arm][:, :, arm].transpose(0, 2, 1)
        AB_arm_T[:, na:] = B[:, arm].transpose(0, 2, 1)
        planned = alphas[None, :, None] * k[:, None, :] + self.U[:, None, :]  # (T, n, nu)
        deviation = np.zeros((n, na + self.nu))                   # [dx | du] per candidate
        dx, du = deviation[:, :na], deviation[:, na:]
        candidates_over_time = np.empty((self.T, n, self.nu))
        for t in range(self.T):
            u = candidates_over_time[t]
            np.matmul(dx, K_arm_T[t], out=u)
            u += planned[t]
            np.maximum(u, self.u_low, out=u)   # np.clip costs several times more per call
            np.minimum(u, self.u_high, out=u)
            np.subtract(u, self.U[t], out=du)
            np.matmul(deviation, AB_arm_T[t], out=dx)  # dx is in deviation: numpy buffers it
        candidates = np.ascontiguousarray(candidates_over_time.transpose(1, 0, 2))
        # Backtracking in rounds of one candidate per worker, the largest steps first: the
        # best of the first round that improves is taken (most cycles need one round).
        best, best_cost = None, cost_before
        for first in range(0, n, self.threads):
            batch = range(first, min(n, first + self.threads))
            states, sensors = self._run_rollouts(x0, candidates[first:batch.stop])
            for j, i in enumerate(batch):
                X = np.vstack([x0[None], states[j]])
                S = np.vstack([sensors[j], self._terminal_sensors(X[-1])[None]])
                cost = self.cost.total(self._quantities(X, S, candidates[i]), target)
                if np.isfinite(cost) and cost < best_cost:
                    best, best_cost = (i, X, S), cost
            if best is not None:
                break
        if best is None:
            self.regularization = min(1e8, self.regularization * 10.0)
            return 0.0, cost_before
        i, X, S = best
        self.U[:] = candidates[i]
        self.X[:], self.S[:] = X, S
        self.regularization = max(1e-6, self.regularization / 3.0)
        return float(alphas[i]), best_cost


class Interpolation:
    """Linear interpolation of matrices given at knot steps, for steps 0..length-1, span by
    span (knot j to knot j + 1) with the weights computed once (the knots are fixed for an
    optimiser): a few products per span instead of gathering the knots for every step
    (0.15x the time for A at 44 x 44)."""

    def __init__(self, knots: list[int], length: int):
        self.length = int(length)
        self.spans = []
        for j in range(len(knots) - 1):
            lo, hi = knots[j], min(knots[j + 1], self.length)
            if lo < hi:
                weight = (np.arange(lo, hi) - lo) / (knots[j + 1] - lo)
                self.spans.append((lo, hi, j, weight))
        self.tail = knots[-1] if knots[-1] < self.length else None  # held from the last knot

    def __call__(self, values: list[np.ndarray]) -> np.ndarray:
        out = np.empty((self.length, *values[0].shape))
        for lo, hi, j, weight in self.spans:
            np.multiply(weight.reshape(-1, *([1] * values[0].ndim)), values[j + 1] - values[j],
                        out=out[lo:hi])
            out[lo:hi] += values[j]
        if self.tail is not None:
            out[self.tail:] = values[-1]
        return out
