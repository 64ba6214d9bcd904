"""The iLQR core: derivative skipping, convergence in free space, monotone accepted cost."""

import numpy as np
import pytest

from packitin_core.catalogue import load_catalogue
from packitin_core.scene import upright_scene
from packitin_core.world import World, WorldOptions, nominal_options
from packitin_mpc.closed_loop import ClosedLoop
from packitin_mpc.controller import MPCOptions, PackingMPC
from packitin_mpc.costs import TaskTarget, load_weights
from packitin_mpc.ilqr import ILQR
from packitin_sim.emulator import Emulator

PRE_PACK_TARGET = np.array([0.5, -0.05, 0.1825])


@pytest.fixture(scope="module")
def free_space_world():
    scene = upright_scene([])
    return World(scene, nominal_options(task_sensors=True, include_objects=False,
                                        object_joints="slide"))


def derivatives_along_a_motion(world, interval):
    reference = ILQR(world, load_weights(), derivative_interval=1)
    x0 = reference.full_state(world.data)
    for _ in range(3):  # a smooth, moving trajectory to linearise about
        reference.iterate(x0, TaskTarget("PRE_PACK", PRE_PACK_TARGET))
    optimizer = ILQR(world, load_weights(), derivative_interval=interval)
    optimizer.U[:] = reference.U
    optimizer.X[0] = x0
    return optimizer._nominal_and_derivatives()


def test_skipped_derivatives_agree_with_full_ones_on_a_smooth_segment(free_space_world):
    full = derivatives_along_a_motion(free_space_world, 1)
    for interval in (5, 10, 20):
        skipped = derivatives_along_a_motion(free_space_world, interval)
        for name, a, b in zip("ABCD", full, skipped, strict=True):
            error = np.linalg.norm(a - b) / np.linalg.norm(a)
            # Stated tolerance (Frobenius norm over the horizon, free motion): dynamics A, B
            # within 1 %; sensor Jacobians C, D (the tip force follows accelerations) 10 %,
            # 15 % at the default interval of 20 (measured 10.8 %).
            tolerance = 0.01 if name in "AB" else (0.10 if interval <= 10 else 0.15)
            assert error < tolerance, (interval, name, error)


def test_accepted_iterations_never_increase_the_cost(free_space_world):
    optimizer = ILQR(free_space_world, load_weights(), derivative_interval=10)
    x0 = optimizer.full_state(free_space_world.data)
    target = TaskTarget("PRE_PACK", PRE_PACK_TARGET)
    costs = []
    for _ in range(8):
        stats = optimizer.iterate(x0, target)
        costs.append(stats.cost)
        assert stats.cost_reduction >= 0.0
    assert all(b <= a + 1e-9 for a, b in zip(costs, costs[1:], strict=False)), costs
    assert costs[-1] < costs[0]


def test_free_space_reaching_gets_the_object_to_the_container_base():
    """MPC against the emulated robot: PRE-PACK, INSERT, then FINE-TUNE in an empty crate."""
    scene = upright_scene([])
    emulator = Emulator(World(scene, WorldOptions(held_mode="rigid")))
    mpc = PackingMPC(scene, MPCOptions(uninformed_physics=True))
    pack = np.array([0.5, -0.05, 0.01 + 0.105 / 2])
    mpc.set_goal(pack, [])
    result = ClosedLoop(emulator, mpc).run(time_limit=8.0, stop_at_fine_tune=True)
    assert result.outcome == "success", result
    assert result.reached_fine_tune_at < 8.0
    assert result.final_distance < 0.03


def test_a_goal_outside_the_container_is_refused():
    scene = upright_scene([(load_catalogue().get("tuna_can"), (0.62, 0.08))])
    mpc = PackingMPC(scene, MPCOptions())
    with pytest.raises(ValueError, match="outside the container"):
        mpc.set_goal(np.array([0.9, 0.0, 0.06]), [])
    with pytest.raises(ValueError, match="finite"):
        mpc.set_goal(np.array([np.nan, 0.0, 0.06]), [])


@pytest.mark.parametrize("held_mode", ["rigid", "suction"])
def test_closed_loop_reaches_the_base_through_contact_with_a_can_in_the_way(held_mode):
    """The pack pose overlaps a tomato tin (the list G): the MPC must get the carton past it,
    by contact, down to the container base (stage FINE_TUNE) within the paper's 20 s."""
    can = load_catalogue().get("tomato_can")
    scene = upright_scene([(can, (0.52, -0.03))])
    world = World(scene, WorldOptions(held_mode=held_mode))
    emulator = Emulator(world)
    mpc = PackingMPC(scene, MPCOptions())
    pack = np.array([0.55, 0.0, 0.01 + 0.105 / 2])
    mpc.set_goal(pack, ["tomato_can"])
    peak_force = []
    loop = ClosedLoop(emulator, mpc)
    result = loop.run(time_limit=20.0, stop_at_fine_tune=True,
                      on_cycle=lambda plan, e: peak_force.append(
                          float(np.linalg.norm(e.external_force))))
    assert result.outcome == "success", result
    assert max(peak_force) > 1.0  # it touched the can on the way down
    # At the base within 6 cm of the pack pose: rounding-level changes of the derivatives
    # (finite-difference step 0.99e-6 to 1.01e-6) move this contact-rich trial's end
    # between 2.3 and 5.7 cm and its time between 12 and 17 s.
    assert result.final_distance < 0.06
    assert mpc.task.inside(mpc.held_position(mpc.full_state(loop.measure())))


def test_states_a_fraction_of_a_step_apart_add_up_to_whole_steps():
    """The warm start and the OR decay follow time even when the MPC plans from states closer
    together than its step (the graph's lockstep hardware moves 2-10 ms between cycles)."""
    from packitin_mpc.controller import StepClock

    dt = 0.006
    for increment in (0.002, 0.0025, 0.004, 0.009, 0.0131):
        clock = StepClock(dt)
        t, total = 1.0, clock.advance(1.0)
        for _ in range(400):
            t += increment
            total += clock.advance(t)
        assert abs(total - (t - 1.0) / dt) <= 1.0, increment
    clock = StepClock(dt)
    clock.advance(5.0)
    assert clock.advance(5.1) == 17
    assert clock.advance(0.5) == 0, "a reset (time went back) counts nothing"
    assert clock.advance(0.5 + 3 * dt) == 3


def test_the_nominal_rollout_is_mujocos_rollout_step_for_step(free_space_world):
    """The optimiser rolls out knot to knot (so derivatives can start on the way): the states
    and sensors must be exactly what one mujoco.rollout over the horizon gives."""
    import mujoco
    from mujoco import rollout

    optimizer = ILQR(free_space_world, load_weights())
    x0 = optimizer.full_state(free_space_world.data)
    optimizer.iterate(x0, TaskTarget("PRE_PACK", PRE_PACK_TARGET))  # controls that move
    controls = optimizer.U.copy()
    optimizer.X[0] = x0
    optimizer._nominal_and_derivatives()
    model = free_space_world.model
    with rollout.Rollout(nthread=0) as runner:
        states, sensors = runner.rollout(model, [mujoco.MjData(model)], x0[None], controls[None],
                                         initial_warmstart=np.zeros((1, model.nv)))
    assert np.array_equal(optimizer.X[1:], states[0])
    assert np.array_equal(optimizer.S[:-1], sensors[0])


def test_the_cost_the_derivatives_come_with_is_the_total_cost(free_space_world):
    """The iteration takes the nominal cost from the derivatives' evaluation of the residuals
    (not a second one): it must be what total() gives, with every residual block active."""
    optimizer = ILQR(free_space_world, load_weights())
    x0 = optimizer.full_state(free_space_world.data)
    target = TaskTarget("PRE_PACK", PRE_PACK_TARGET, yaw_axis=np.array([0.0, 1.0]))
    optimizer.iterate(x0, target)  # controls that move
    optimizer.X[0] = x0
    _, _, C, D = optimizer._nominal_and_derivatives()
    quantities = optimizer._quantities(optimizer.X, optimizer.S, optimizer.U)
    cost, (l_x, l_u, l_xx, l_uu, l_ux) = optimizer._cost_derivatives(quantities, target, C, D)
    assert cost == optimizer.cost.total(quantities, target) > 0.0
    T, nx, nu = optimizer.T, optimizer.nx, optimizer.nu
    assert (l_x.shape, l_u.shape, l_xx.shape, l_uu.shape, l_ux.shape) == (
        (T + 1, nx), (T, nu), (T + 1, nx, nx), (T, nu, nu), (T, nu, nx))
    optimizer.close()


def pressing_on_the_can(scene, options, knots_in_contact: int = 0):
    """The MPC of a scene whose tomato tin is in G, run until the carton presses on it (and
    its current plan touches an object at `knots_in_contact` knots or more)."""
    emulator = Emulator(World(scene, WorldOptions(held_mode="rigid")))
    mpc = PackingMPC(scene, options)
    mpc.set_goal(np.array([0.55, 0.0, 0.01 + 0.105 / 2]), ["tomato_can"])

    class Touched(Exception):
        pass

    def stop_at_contact(plan, e):
        if np.linalg.norm(e.external_force) > 2.0:
            if knots_in_contact:
                mpc.optimizer._nominal_and_derivatives()  # the plan's own knots
                if mpc.optimizer._contact_knots < knots_in_contact:
                    return
            raise Touched

    with pytest.raises(Touched):
        ClosedLoop(emulator, mpc).run(time_limit=20.0, on_cycle=stop_at_contact)
    return mpc


def test_derivatives_in_contact_do_not_depend_on_the_thread_count():
    """Knots go to whichever worker is free first; the derivatives must not depend on which
    one computed which (each knot's solver starts from the nominal rollout's warm start, not
    from whatever that worker's data held), here with the carton pressing on the can."""
    can = load_catalogue().get("tomato_can")
    mpc = pressing_on_the_can(upright_scene([(can, (0.52, -0.03))]), MPCOptions())
    x0, controls = mpc.optimizer.X[0].copy(), mpc.optimizer.U.copy()
    results = []
    for threads in (1, 2, 3):
        optimizer = ILQR(mpc.world, load_weights(), threads=threads)
        optimizer.U[:], optimizer.X[0] = controls, x0
        results.append(optimizer._nominal_and_derivatives())
        optimizer.close()
    for other in results[1:]:
        for name, a, b in zip("ABCD", results[0], other, strict=True):
            assert np.array_equal(a, b), (name, np.abs(a - b).max())


def textbook_gains(A, B, l_x, l_u, l_xx, l_uu, l_ux, regularization):
    """The regularised Gauss-Newton backward pass written out (Tassa et al. 2012, eq. 11)."""
    T, nu = B.shape[0], B.shape[2]
    V_x, V_xx = l_x[T], l_xx[T]
    k, K = np.zeros((T, nu)), np.zeros((T, nu, A.shape[1]))
    for t in range(T - 1, -1, -1):
        Q_x, Q_u = l_x[t] + A[t].T @ V_x, l_u[t] + B[t].T @ V_x
        Q_xx = l_xx[t] + A[t].T @ V_xx @ A[t]
        Q_ux = l_ux[t] + B[t].T @ V_xx @ A[t]
        Q_uu = l_uu[t] + B[t].T @ V_xx @ B[t]
        reg = Q_uu + regularization * np.eye(nu)
        k[t], K[t] = -np.linalg.solve(reg, Q_u), -np.linalg.solve(reg, Q_ux)
        V_x = Q_x + K[t].T @ Q_uu @ k[t] + K[t].T @ Q_u + Q_ux.T @ k[t]
        V_xx = Q_xx + K[t].T @ Q_uu @ K[t] + K[t].T @ Q_ux + Q_ux.T @ K[t]
    return k, K


def test_the_backward_pass_gives_the_textbook_gains(free_space_world):
    optimizer = ILQR(free_space_world, load_weights(), derivative_interval=10)
    T, nx, nu = optimizer.T, optimizer.nx, optimizer.nu
    rng = np.random.default_rng(3)
    A = np.eye(nx) + 0.05 * rng.standard_normal((T, nx, nx))
    B = 0.05 * rng.standard_normal((T, nx, nu))

    def psd(n, count):
        M = rng.standard_normal((count, n, n))
        return M @ M.transpose(0, 2, 1) / n + 0.1 * np.eye(n)

    l_xx, l_uu = psd(nx, T + 1), psd(nu, T)
    l_ux = 0.05 * rng.standard_normal((T, nu, nx))
    l_x, l_u = rng.standard_normal((T + 1, nx)), rng.standard_normal((T, nu))
    optimizer.regularization = 0.3
    k, K = optimizer._backward(A, B, l_x, l_u, l_xx, l_uu, l_ux)
    k_ref, K_ref = textbook_gains(A, B, l_x, l_u, l_xx, l_uu, l_ux, 0.3)
    np.testing.assert_allclose(k, k_ref, rtol=1e-8, atol=1e-10 * np.abs(k_ref).max())
    np.testing.assert_allclose(K, K_ref, rtol=1e-8, atol=1e-10 * np.abs(K_ref).max())
    # An indefinite control Hessian is not used: regularisation grows until it is positive.
    l_uu[T // 2] = -10.0 * np.eye(nu)
    optimizer.regularization = 1e-3
    optimizer._backward(A, B, l_x, l_u, l_xx, l_uu, l_ux)
    assert optimizer.regularization >= 1.0
    optimizer.close()


def whole_scene_derivatives(optimizer, t):
    """A, B, C, D at step t from mjd_transitionFD on the whole scene (the reference)."""
    import mujoco

    from packitin_mpc.ilqr import FULL_STATE

    m, d = optimizer.model, optimizer._datas[0]
    mujoco.mj_setState(m, d, optimizer.X[t], FULL_STATE)
    d.ctrl[:] = optimizer.U[min(t, optimizer.T - 1)]
    d.qacc_warmstart[:] = optimizer._warmstarts[t]
    mujoco.mj_forward(m, d)
    untouched = optimizer._untouched_objects(d)
    n = 2 * m.nv
    A, B = np.zeros((n, n)), np.zeros((n, m.nu))
    C, D = np.zeros((m.nsensordata, n)), np.zeros((m.nsensordata, m.nu))
    mujoco.mjd_transitionFD(m, d, optimizer.eps, False, A, B, C, D)
    r = optimizer.reduced
    full = [A[np.ix_(r, r)], B[r], C[:, r], D]
    optimizer._quasi_static(full[0], full[1], untouched)
    return full, untouched


def test_knots_differenced_on_the_robot_and_touched_objects_match_the_whole_scene():
    """Each knot's derivatives come from a model of the robot and only the objects it touches:
    they must equal the whole scene's, in free motion (five objects, none touched) and with
    the carton pressing on a can while another can stands apart."""
    from packitin_sim.scene_generator import generate_scene

    scene = generate_scene(0)
    world = World(scene, nominal_options(task_sensors=True, object_joints="slide"))
    optimizer = ILQR(world, load_weights(), threads=1)
    x0 = optimizer.full_state(world.data)
    optimizer.iterate(x0, TaskTarget("PRE_PACK", PRE_PACK_TARGET))  # controls that move
    optimizer.X[0] = x0
    optimizer._nominal_and_derivatives()
    for t in (0, 40, 100):
        *part, touched = optimizer._fd_at(t, 0)
        full, untouched = whole_scene_derivatives(optimizer, t)
        assert not touched and len(untouched) == 5, "the robot must be in free space"
        for name, a, b in zip("ABCD", part, full, strict=True):
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-9 * max(1.0, np.abs(b).max()),
                                       err_msg=f"{name} at step {t}, free motion")
    optimizer.close()

    catalogue = load_catalogue()
    scene = upright_scene([(catalogue.get("tomato_can"), (0.52, -0.03)),
                           (catalogue.get("soup_can"), (0.45, 0.12))])
    # Interval 10: knots at every 10th step, three or more of them in contact on this press.
    # The catalogue's condim 4: with the MPC's condim 3 the press goes otherwise (both cans
    # touched).
    optimizer = pressing_on_the_can(scene, MPCOptions(threads=1, derivative_interval=10,
                                                      contact_condim=0),
                                    knots_in_contact=3).optimizer
    optimizer._nominal_and_derivatives()
    in_contact = compared = 0
    for t in range(0, 101, 10):
        *part, touched = optimizer._fd_at(t, 0)
        full, untouched = whole_scene_derivatives(optimizer, t)
        in_contact += bool(touched)
        if not touched and robot_clearance(optimizer, t) < 1e-4:
            # On the brink (the press's contact comes and goes by microns): the whole scene's
            # perturbed steps touch the can that the nominal state does not, and the part model
            # leaves it out by design. Compared where the contact set is clear.
            continue
        compared += 1
        assert untouched == [1] if touched else untouched == [0, 1]
        assert touched == (() if untouched == [0, 1] else (0,))
        # In contact the two models' constraint solves agree to a few 1e-9 (relative), not
        # bit for bit.
        for name, a, b in zip("ABCD", part, full, strict=True):
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-6 * max(1.0, np.abs(b).max()),
                                       err_msg=f"{name} at step {t}, contact {touched}")
    assert in_contact >= 3 and compared >= 6, (in_contact, compared)
    optimizer.close()


def robot_clearance(optimizer, t, distmax=0.01):
    """The smallest distance between the robot (with the carton) and an object at step t."""
    import mujoco

    from packitin_mpc.ilqr import FULL_STATE

    m, d = optimizer.model, optimizer._datas[0]
    mujoco.mj_setState(m, d, optimizer.X[t], FULL_STATE)
    mujoco.mj_forward(m, d)
    robot = [g for g in range(m.ngeom) if m.geom_bodyid[g] in optimizer._robot_bodies]
    objects = [g for g in range(m.ngeom) if m.geom_bodyid[g] in optimizer._object_body_index]
    return min(mujoco.mj_geomDistance(m, d, a, b, distmax, None) for a in robot for b in objects)


def test_the_backward_pass_over_the_coupled_rows_gives_the_whole_states_gains():
    """An object the robot touches at no knot is left out of the backward pass: the gains must
    be those of the whole reduced state (its columns of K zero), here with the carton pressing
    on one can while another stands apart, and in free motion (the arm alone)."""
    catalogue = load_catalogue()
    scene = upright_scene([(catalogue.get("tomato_can"), (0.52, -0.03)),
                           (catalogue.get("soup_can"), (0.45, 0.12))])
    mpc = pressing_on_the_can(scene, MPCOptions(threads=1), knots_in_contact=1)
    optimizer = mpc.optimizer
    n_arm, half = 7, optimizer.nx // 2
    target = mpc.task.target()
    for label, controls in (("contact", optimizer.U.copy()), ("free", np.zeros_like(optimizer.U))):
        optimizer.U[:] = controls
        if label == "free":  # the arm lifted clear of the cans
            optimizer.X[0] = optimizer.full_state(World(scene, nominal_options(
                task_sensors=True, object_joints="slide")).data)
        A, B, C, D = optimizer._nominal_and_derivatives()
        soup = n_arm + 3 + np.arange(3)
        coupled = set(optimizer._coupled.tolist())
        if label == "contact":
            assert set(soup) & coupled == set() and n_arm in coupled, "the tin only is coupled"
        else:
            assert coupled == set(range(n_arm)) | set(range(half, half + n_arm))
        quantities = optimizer._quantities(optimizer.X, optimizer.S, optimizer.U)
        _, derivatives = optimizer._cost_derivatives(quantities, target, C, D)
        regularization = optimizer.regularization
        k, K = optimizer._backward_coupled(A, B, *derivatives)
        optimizer.regularization = regularization
        k_all, K_all = optimizer._backward(A, B, *derivatives)
        # Equal up to rounding: the two passes multiply matrices of different sizes (BLAS
        # sums in other orders), and the press's Q_uu is near singular (regularisation ~1e-4),
        # which amplifies rounding to a few 1e-8 of the largest gain; a row left out wrongly
        # changes gains at order one.
        np.testing.assert_allclose(k, k_all, rtol=0, atol=1e-6 * np.abs(k_all).max())
        np.testing.assert_allclose(K, K_all, rtol=0, atol=1e-6 * np.abs(K_all).max())
        left_out = sorted(set(range(optimizer.nx)) - coupled)
        assert np.all(K[:, :, left_out] == 0.0)
    optimizer.close()


class RecordingSensor:
    """Object states shifted from the truth by a known offset, counting what it saw."""

    OFFSET = np.array([0.0, 0.02, 0.0])

    def __init__(self):
        self.steps, self.measured = 0, []

    def observe(self, emulator):
        self.steps += 1

    def measure(self, emulator):
        w = emulator.world
        objects = {}
        for name in w.object_names:
            pos, quat = w.object_pose(name)
            objects[name] = (pos + self.OFFSET, quat)
        self.measured.append(objects)
        return objects, {name: np.zeros(6) for name in objects}


def test_the_closed_loop_plans_from_the_sensor_and_commands_at_once_when_not_delayed():
    scene = upright_scene([(load_catalogue().get("tuna_can"), (0.62, 0.08))])
    commands = {}
    for delayed in (True, False):
        emulator = Emulator(World(scene, WorldOptions(held_mode="rigid")))
        mpc = PackingMPC(scene, MPCOptions(horizon=20, threads=1))
        mpc.set_goal(np.array([0.5, -0.05, 0.01 + 0.105 / 2]), [])
        sensor = RecordingSensor()
        loop = ClosedLoop(emulator, mpc, cycle=0.02, delayed=delayed, sensor=sensor)
        stamps = commands[delayed] = []
        loop.run(time_limit=0.06, on_cycle=lambda plan, e, stamps=stamps: stamps.append(
            (plan.start_time, e.last_command_time)))
        # Every physics step was observed; the MPC's state holds the sensor's object poses.
        assert sensor.steps == 60
        x = mpc.full_state(loop.measure())
        name, qadr = mpc.world.object_names[0], int(mpc.world.object_qpos[0])
        np.testing.assert_allclose(x[1 + qadr:1 + qadr + 3], sensor.measured[-1][name][0])
    # Delayed, each plan was sent a cycle after the state it started from; else at that state.
    for start, sent in commands[True]:
        assert sent == pytest.approx(start + 0.02)
    for start, sent in commands[False]:
        assert sent == pytest.approx(start)
