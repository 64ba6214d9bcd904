"""The emulated Panda: PD + FF tracking, the suction pump and the force safety stop."""

import dataclasses
import math

import mujoco
import numpy as np
import pytest

from packitin_core import panda
from packitin_core.catalogue import ObjectSpec
from packitin_core.world import SuctionLimits, World, WorldOptions
from packitin_sim.emulator import (
    PUMP_DETACHED,
    PUMP_HOLDING,
    PUMP_OFF,
    ControllerConfig,
    Emulator,
)

from sim_scenes import catalogue_object, hand_built_scene

NAMES = list(panda.JOINT_NAMES)


@pytest.fixture
def world():
    return World(hand_built_scene([(catalogue_object("tuna_can"), (0.62, 0.08))]),
                 WorldOptions(suction=SuctionLimits(max_pull_force=40.0, max_moment=2.0)))


def sinusoid(t, amplitude=0.15, frequency=0.5):
    """Every joint swings away from HOME and back: starts at HOME, at rest."""
    w = 2 * math.pi * frequency
    sign = np.array([1, -1, 1, -1, 1, -1, 1])
    q = panda.HOME_QPOS + sign * amplitude * (1 - np.cos(w * t))
    qd = sign * amplitude * w * np.sin(w * t)
    qdd = sign * amplitude * w * w * np.cos(w * t)
    return q, qd, qdd


def tracking_error(world, feed_forward: bool) -> float:
    """Max joint error tracking 2 s of a sinusoid around HOME, sent as one trajectory."""
    # Feed-forward from inverse dynamics of the nominal (rigid-pump) model, as the MPC computes
    # it; gravity is excluded by gravcomp, as on the robot.
    nominal = World(world.nominal_scene, WorldOptions(held_mode="rigid", timestep=0.001))
    inverse = mujoco.MjData(nominal.model)
    inverse.qpos[:] = nominal.home_qpos
    times = np.arange(0.0, 2.0, 0.01)
    points = []
    for t in times:
        q, qd, qdd = sinusoid(t)
        effort = np.zeros(7)
        if feed_forward:
            inverse.qpos[nominal.arm_qpos], inverse.qvel[nominal.arm_dof] = q, qd
            inverse.qacc[:] = 0.0
            inverse.qacc[nominal.arm_dof] = qdd
            mujoco.mj_inverse(nominal.model, inverse)
            effort = inverse.qfrc_inverse[nominal.arm_dof].copy()
        points.append(dict(time=t, positions=q.tolist(), velocities=qd.tolist(),
                           efforts=effort.tolist()))
    emulator = Emulator(world, ControllerConfig(command_timeout=10.0))
    emulator.command(emulator.validate(NAMES, points, 0.0))
    worst = 0.0
    for _ in range(int(1.95 / world.model.opt.timestep)):
        emulator.step()
        q_now, _ = world.arm_state()
        worst = max(worst, float(np.abs(q_now - sinusoid(emulator.time)[0]).max()))
    return worst


def test_pd_ff_tracks_a_trajectory(world):
    # Stated tolerance: 5 mrad with inverse-dynamics feed-forward, 30 mrad with PD alone.
    with_ff = tracking_error(world, feed_forward=True)
    assert with_ff < 0.005, with_ff
    pd_only = tracking_error(world, feed_forward=False)
    assert pd_only < 0.03, pd_only
    assert with_ff < pd_only  # the feed-forward really is used


def test_without_commands_the_robot_holds_and_carries_the_object(world):
    emulator = Emulator(world)
    q0, _ = world.arm_state()
    held0, _ = world.object_pose("passata")
    emulator.step(1000)
    q1, _ = world.arm_state()
    assert np.abs(q1 - q0).max() < 1e-4
    assert np.linalg.norm(world.object_pose("passata")[0] - held0) < 1e-3
    assert emulator.pump.state == PUMP_HOLDING
    # The cup carries the carton's weight (0.52 kg) and no moment.
    assert emulator.pump.pull_force == pytest.approx(0.52 * 9.81, rel=0.05)
    assert emulator.pump.moment < 0.01


def test_a_stale_plan_is_not_followed(world):
    emulator = Emulator(world, ControllerConfig(command_timeout=0.1))
    target = panda.HOME_QPOS + np.array([0.3, 0, 0, 0, 0, 0, 0])
    emulator.command(emulator.validate(NAMES, [dict(time=5.0, positions=target.tolist())], 0.0))
    emulator.step(1000)  # 1 s: the plan went stale after 0.1 s
    q, _ = world.arm_state()
    assert abs(q[0] - panda.HOME_QPOS[0]) < 0.05 and abs(q[0] - target[0]) > 0.25


def test_with_a_command_delay_a_trajectory_acts_that_long_after_its_start(world):
    emulator = Emulator(world, ControllerConfig(command_delay=0.04))
    first = panda.HOME_QPOS + np.array([0.2, 0, 0, 0, 0, 0, 0])
    second = panda.HOME_QPOS + np.array([-0.2, 0, 0, 0, 0, 0, 0])
    emulator.command(emulator.validate(NAMES, [dict(time=0.0, positions=first.tolist())], 0.0))
    assert emulator.trajectory is None  # its start was now: it acts from the step at 0.04 s
    emulator.step(40)
    assert emulator.trajectory is None
    emulator.step(1)
    assert emulator.trajectory is not None and emulator.trajectory.positions[0][0] == first[0]
    # The next one, started 0.04 s on, takes over at 0.08 s; the first acts until then.
    emulator.command(emulator.validate(NAMES, [dict(time=0.0, positions=second.tolist())],
                                       emulator.time))
    emulator.step(40)
    assert emulator.trajectory.positions[0][0] == first[0]
    emulator.step(1)
    assert emulator.trajectory.positions[0][0] == second[0]
    # Stamped longer ago than the delay, a trajectory acts on arrival.
    emulator.command(emulator.validate(NAMES, [dict(time=0.0, positions=first.tolist())],
                                       emulator.time - 0.1))
    assert emulator.trajectory.positions[0][0] == first[0]


def test_without_a_command_delay_a_trajectory_acts_from_its_start_or_on_arrival(world):
    """One stamped in the past acts at once; one that starts later (a plan made for the moment
    it takes effect) waits for its start while the current one goes on."""
    emulator = Emulator(world)
    target = panda.HOME_QPOS + np.array([0.2, 0, 0, 0, 0, 0, 0])
    past = emulator.validate(NAMES, [dict(time=0.0, positions=target.tolist())], 0.0)
    emulator.command(past)
    assert emulator.trajectory is past
    later = emulator.validate(NAMES, [dict(time=0.0, positions=(target + 0.1).tolist())],
                              emulator.time + 0.05)
    emulator.command(later)
    assert emulator.trajectory is past
    emulator.step(49)
    assert emulator.trajectory is past
    emulator.step(2)
    assert emulator.trajectory is later


@pytest.mark.parametrize("pull, holds", [(20.0, True), (30.0, True), (50.0, False)])
def test_the_cup_lets_go_only_beyond_its_limit(world, pull, holds):
    emulator = Emulator(world)
    emulator.step(100)
    world.data.xfrc_applied[world.held_body, :3] = [0.0, 0.0, -pull]
    emulator.step(300)
    world.data.xfrc_applied[:] = 0.0
    emulator.step(300)
    tip, _ = panda.tip_pose(world.model, world.data)
    below_tip = tip[2] - world.object_pose("passata")[0][2]
    if holds:
        assert emulator.pump.state == PUMP_HOLDING
        assert below_tip == pytest.approx(0.5 * 0.105, abs=0.003)
    else:
        assert emulator.pump.state == PUMP_DETACHED
        assert "detached" in emulator.fault
        assert below_tip > 0.1  # it fell


def test_moment_beyond_the_limit_peels_the_object_off(world):
    emulator = Emulator(world)
    world.data.xfrc_applied[world.held_body, 3:] = [3.0, 0.0, 0.0]  # 3 Nm > 2 Nm
    emulator.step(300)
    assert emulator.pump.state == PUMP_DETACHED


def test_drop_off_and_vacuum_again(world):
    emulator = Emulator(world)
    emulator.drop_off()
    assert emulator.pump.state == PUMP_OFF
    emulator.step(300)
    assert "no object" in emulator.vacuum()  # it fell away from the tip
    assert emulator.pump.state != PUMP_HOLDING


def test_rigid_mode_never_lets_go():
    world = World(hand_built_scene([]), WorldOptions(held_mode="rigid"))
    emulator = Emulator(world)
    world.data.xfrc_applied[world.held_body, :3] = [0.0, 0.0, -200.0]
    emulator.step(200)
    assert emulator.pump.state == PUMP_HOLDING
    assert "rigid" in emulator.drop_off()


def press_down(force_limit: float) -> Emulator:
    """Lower the held carton 10 cm onto a tall box standing under it."""
    pedestal = ObjectSpec("pedestal", "box", (0.12, 0.12, 0.3), 5.0, 0.8)
    world = World(hand_built_scene([(pedestal, (0.5, 0.0))]), WorldOptions())
    emulator = Emulator(world, ControllerConfig(force_limit=force_limit, command_timeout=10.0))
    jac = np.zeros((3, world.model.nv))
    mujoco.mj_jacSite(world.model, world.data, jac, None, world.tip_site)
    down = np.linalg.pinv(jac[:, world.arm_dof]) @ np.array([0.0, 0.0, -0.1])
    target = panda.HOME_QPOS + down
    points = [dict(time=float(t), positions=(panda.HOME_QPOS + s * down).tolist())
              for t, s in ((0.0, 0.0), (1.0, 1.0), (3.0, 1.0))]
    emulator.command(emulator.validate(NAMES, points, 0.0))
    emulator.peak_force = 0.0
    for _ in range(2000):
        emulator.step()
        emulator.peak_force = max(emulator.peak_force, float(np.linalg.norm(
            emulator.external_force)))
    emulator.target = target
    return emulator


def test_the_robot_stops_when_the_external_force_exceeds_the_limit():
    unlimited = press_down(math.inf)
    assert unlimited.peak_force > 20.0 and not unlimited.force_stopped
    stopped = press_down(15.0)
    assert stopped.force_stopped and "exceeded the limit 15.0 N" in stopped.fault
    # After the stop it holds: it does not keep pushing towards the target.
    q, _ = stopped.world.arm_state()
    q_unlimited, _ = unlimited.world.arm_state()
    assert np.linalg.norm(q - stopped.target) > np.linalg.norm(q_unlimited - unlimited.target)
    assert stopped.peak_force < unlimited.peak_force


@pytest.mark.parametrize("held_mode", ["suction", "rigid"])
def test_a_scene_of_deeply_overlapping_objects_is_refused_by_name(held_mode):
    """Two tins 2 cm into each other are refused before any step, with the pair named; tins
    that touch are not (generated scenes interpenetrate by 1.3 mm at most over 300 seeds)."""
    tin = catalogue_object("tomato_can")
    other = dataclasses.replace(tin, name="tomato_can_2")
    diameter = 2 * tin.size[0]
    with pytest.raises(ValueError, match=r"'tomato_can' and 'tomato_can_2' overlap by 2\.0 cm"):
        World(hand_built_scene([(tin, (0.5, 0.0)), (other, (0.5 + diameter - 0.02, 0.0))]),
              WorldOptions(held_mode=held_mode))
    World(hand_built_scene([(tin, (0.5, 0.0)), (other, (0.5 + diameter - 0.001, 0.0))]),
          WorldOptions(held_mode=held_mode))
