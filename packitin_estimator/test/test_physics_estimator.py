"""The ROS-free estimator core: measured when seen, physics when hidden, bad input refused."""

import math

import mujoco
import numpy as np
import pytest

from packitin_core import panda
from packitin_estimator.physics_estimator import (
    OBSERVED,
    PREDICTED,
    EstimatorConfig,
    InputError,
    PhysicsEstimator,
)
from packitin_sim.pushing_episodes import PushingEpisode, standing_scene
from packitin_sim.scene_generator import generate_scene

TUNA_AT = (0.58, 0.0)
SOUP_AT = (0.50, 0.09)


def two_cans():
    return standing_scene({"tuna_can": TUNA_AT, "soup_can": SOUP_AT})


def feed_all(est, world, t, names=None):
    """One mocap frame of the true poses of `names` (default all) and a joint state."""
    q, qd = world.arm_state()
    est.add_joint_state(t, q, qd)
    for name in names if names is not None else est.names:
        pos, quat = world.object_pose(name)
        est.add_measurement(t, name, pos, quat, True)


def by_name(estimates):
    return {e.name: e for e in estimates}


def test_with_every_body_visible_the_estimates_are_the_measurements():
    scene = two_cans()
    est = PhysicsEstimator(scene)
    rng = np.random.default_rng(1)
    measured = {}
    for k in range(1, 30):
        t = k / 120.0
        est.add_joint_state(t, panda.HOME_QPOS, np.zeros(7))
        for name in est.names:
            placed = scene.placed(name).pos if name != "passata" else (0.5, 0.0, 0.3)
            pos = np.asarray(placed) + rng.normal(0.0, 0.001, 3)
            quat = np.array([1.0, 0.0, 0.0, 0.0]) + rng.normal(0.0, 0.001, 4)
            quat /= np.linalg.norm(quat)
            est.add_measurement(t, name, pos, quat, True)
            measured[name] = (pos, quat)
        estimates = by_name(est.update(t))
    for name, (pos, quat) in measured.items():
        e = estimates[name]
        assert e.source == OBSERVED and e.observed
        np.testing.assert_array_equal(e.pos, pos)
        np.testing.assert_allclose(e.quat, quat, atol=1e-12)
        assert e.time_since_seen == 0.0


def push_episode(occluded_after=1.0):
    """The arm lowers the held carton beside the tuna can and pushes it 4 cm along +x; from
    `occluded_after` s on, the mocap never sees the can."""
    scene = two_cans()
    z_low = 0.01 + 0.01 + scene.object_to_pack_spec.height  # carton 1 cm above the floor
    path = [(0.0, np.array([0.49, 0.0, 0.30])), (1.0, np.array([0.49, 0.0, z_low])),
            (3.0, np.array([0.55, 0.0, z_low])), (3.5, np.array([0.55, 0.0, 0.30]))]
    return scene, PushingEpisode(scene, path=path)


def test_an_occluded_object_pushed_by_the_robot_follows_the_ground_truth():
    scene, episode = push_episode()
    est = PhysicsEstimator(scene)
    rows = []  # (time, truth, estimate, last seen, source)
    last_seen = {}

    def on_mocap(t, readings):
        for r in readings:
            valid = r.valid and not (r.name == "tuna_can" and t > 1.0)
            est.add_measurement(t, r.name, r.pos, r.quat, valid)
            if valid:
                last_seen[r.name] = r.pos.copy()

    def on_tick(tick):
        e = by_name(est.update(tick.time))["tuna_can"]
        rows.append((tick.time, tick.truth["tuna_can"][0], e.pos, last_seen["tuna_can"],
                     e.source))

    episode.run(lambda t, q, qd: est.add_joint_state(t, q, qd), on_mocap, on_tick, 60.0)
    truth = np.array([r[1] for r in rows])
    estimate = np.array([r[2] for r in rows])
    held = np.array([r[3] for r in rows])
    hidden = np.array([r[0] > 1.0 + est.config.lost_timeout for r in rows])
    assert all(r[4] == PREDICTED for r, h in zip(rows, hidden, strict=True) if h)
    moved = np.linalg.norm(truth[-1] - truth[0])
    assert moved > 0.03, "the push should move the can by several cm"
    error = np.linalg.norm(estimate - truth, axis=1)[hidden]
    hold_error = np.linalg.norm(held - truth, axis=1)[hidden]
    assert error.max() < 0.005
    assert error[-1] < 0.003 and hold_error[-1] > 0.03


def test_a_body_without_fresh_measurements_for_longer_than_the_timeout_is_predicted():
    scene = two_cans()
    est = PhysicsEstimator(scene, EstimatorConfig(lost_timeout=0.05))
    world = est.world
    for k in range(1, 13):
        feed_all(est, world, k / 120.0)
        est.update()
    t_seen = 12 / 120.0
    # The tuna can stops coming (a driver that goes silent); the rest keep coming.
    for k in range(13, 40):
        t = k / 120.0
        feed_all(est, world, t, ["soup_can", "passata"])
        e = by_name(est.update())["tuna_can"]
        expected = OBSERVED if t - t_seen <= 0.05 else PREDICTED
        assert e.source == expected, t
        assert e.time_since_seen == pytest.approx(t - t_seen)
    # An explicit invalid flag means lost at once, without waiting for the timeout.
    est.add_measurement(40 / 120.0, "soup_can", valid=False)
    assert by_name(est.update())["soup_can"].source == PREDICTED
    # Never seen at all: predicted from the scene's pose, time since seen infinite.
    fresh = PhysicsEstimator(scene)
    fresh.add_joint_state(0.01, panda.HOME_QPOS)
    e = by_name(fresh.update())["tuna_can"]
    assert e.source == PREDICTED and math.isinf(e.time_since_seen)
    np.testing.assert_allclose(e.pos, scene.placed("tuna_can").pos, atol=1e-3)


@pytest.mark.parametrize("name, pos, quat, reason", [
    ("tuna_can", [0.58, math.nan, 0.03], [1, 0, 0, 0], "pose_nan"),
    ("tuna_can", [0.58, 0.0, 0.03], [1, 0, math.inf, 0], "pose_nan"),
    ("tuna_can", [0.58, 0.0, 0.03], [0.9, 0.0, 0.0, 0.0], "quaternion_norm"),
    ("tuna_can", [0.58, 0.0, 0.03], [0, 0, 0, 0], "quaternion_norm"),
    ("robot_base", [0.0, 0.0, 0.0], [1, 0, 0, 0], "unknown_body"),
])
def test_bad_measurements_are_refused_and_the_estimate_carries_on(name, pos, quat, reason):
    est = PhysicsEstimator(two_cans())
    feed_all(est, est.world, 0.01)
    before = by_name(est.update())["tuna_can"]
    with pytest.raises(InputError) as error:
        est.add_measurement(0.02, name, pos, quat, True)
    assert error.value.reason == reason
    est.add_joint_state(0.02, panda.HOME_QPOS)
    after = by_name(est.update())["tuna_can"]
    np.testing.assert_array_equal(after.pos, before.pos)
    assert after.source == OBSERVED


def test_nearly_unit_quaternions_are_normalised():
    est = PhysicsEstimator(two_cans())
    est.add_measurement(0.01, "tuna_can", [0.58, 0.0, 0.03], [1.004, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(by_name(est.update())["tuna_can"].quat, [1.0, 0.0, 0.0, 0.0])


def test_out_of_order_and_duplicate_stamps():
    est = PhysicsEstimator(two_cans())
    est.add_measurement(0.10, "tuna_can", [0.58, 0.0, 0.03], [1, 0, 0, 0])
    with pytest.raises(InputError) as error:
        est.add_measurement(0.05, "tuna_can", [0.60, 0.0, 0.03], [1, 0, 0, 0])
    assert error.value.reason == "mocap_out_of_order"
    assert not est.add_measurement(0.10, "tuna_can", [0.61, 0.0, 0.03], [1, 0, 0, 0])
    est.add_joint_state(0.10, panda.HOME_QPOS)
    assert not est.add_joint_state(0.10, panda.HOME_QPOS)  # duplicate: ignored
    with pytest.raises(InputError) as error:
        est.add_joint_state(0.09, panda.HOME_QPOS)
    assert error.value.reason == "joint_out_of_order"
    np.testing.assert_array_equal(by_name(est.update())["tuna_can"].pos, [0.58, 0.0, 0.03])


@pytest.mark.parametrize("positions, velocities, reason", [
    (panda.HOME_QPOS[:6], None, "joint_size"),
    (np.r_[panda.HOME_QPOS, 0.0], None, "joint_size"),
    (np.r_[math.nan, panda.HOME_QPOS[1:]], None, "joint_nan"),
    (panda.HOME_QPOS, np.zeros(6), "joint_size"),
])
def test_bad_joint_states_are_refused(positions, velocities, reason):
    est = PhysicsEstimator(two_cans())
    with pytest.raises(InputError) as error:
        est.add_joint_state(0.01, positions, velocities)
    assert error.value.reason == reason
    assert not math.isfinite(est.data_time)


def test_the_arm_follows_interpolated_joint_states_and_the_held_object_follows_the_tip():
    est = PhysicsEstimator(two_cans())
    q0, q1 = panda.HOME_QPOS, panda.HOME_QPOS + np.array([0.2, 0.1, 0.0, 0.1, 0.0, 0.0, 0.3])
    est.add_joint_state(0.0, q0)
    est.add_joint_state(0.1, q1)
    np.testing.assert_allclose(est.arm_position(0.05), 0.5 * (q0 + q1))
    est.update(0.1)
    w = est.world
    np.testing.assert_allclose(est.data.qpos[w.arm_qpos], q1, atol=1e-9)
    held = by_name(est.estimates)["passata"]
    tip, rot = panda.tip_pose(est.model, est.data)
    height = est.scene.object_to_pack_spec.height
    np.testing.assert_allclose(held.pos, tip + rot[:, 2] * 0.5 * height, atol=1e-6)
    assert held.source == PREDICTED  # not seen: from the model, on the tip
    # Extrapolation with the last velocity, for at most max_extrapolation.
    far = est.arm_position(0.1 + 10.0)
    np.testing.assert_allclose(far, q1 + (q1 - q0) / 0.1 * est.config.max_extrapolation)


def test_a_released_held_object_stops_colliding_and_keeps_its_last_measurement():
    est = PhysicsEstimator(two_cans())
    est.add_measurement(0.01, "passata", [0.5, 0.0, 0.2], [1, 0, 0, 0])
    est.set_held_attached(False)
    held_geoms = est.model.geom_bodyid == est.world.held_body
    assert not est.model.geom_contype[held_geoms].any()
    est.add_measurement(0.2, "passata", valid=False)
    e = by_name(est.update(0.2))["passata"]
    assert e.source == PREDICTED
    np.testing.assert_allclose(e.pos, [0.5, 0.0, 0.2])
    est.set_held_attached(True)
    assert est.model.geom_contype[held_geoms].all()


def reacquire_overlapping(timeconst: float, overlap: float = 0.02):
    """The tuna can is hidden, then seen again `overlap` deep in the soup can standing next to
    it (the soup can's prediction was wrong). Returns the soup can's top speed and its final
    distance from the tuna can, and the distance at which they just touch."""
    scene = standing_scene({"tuna_can": (0.51, 0.0), "soup_can": (0.59, 0.0)})
    est = PhysicsEstimator(scene, EstimatorConfig(reacquire_blend=0.5,
                                                  reacquire_timeconst=timeconst))
    touching = scene.spec("tuna_can").radius + scene.spec("soup_can").radius
    z = scene.placed("tuna_can").pos[2]
    t = 0.0
    for _ in range(10):
        t += 1 / 120
        est.add_joint_state(t, panda.HOME_QPOS)
        est.add_measurement(t, "tuna_can", [0.51, 0.0, z], [1, 0, 0, 0])
        est.update()
    est.add_measurement(t + 1 / 120, "tuna_can", valid=False)
    for _ in range(20):
        t += 1 / 120
        est.add_joint_state(t, panda.HOME_QPOS)
        assert by_name(est.update())["tuna_can"].source == PREDICTED
    seen_x = 0.59 - touching + overlap
    speeds = []
    for _ in range(96):
        t += 1 / 120
        est.add_joint_state(t, panda.HOME_QPOS)
        est.add_measurement(t, "tuna_can", [seen_x, 0.0, z], [1, 0, 0, 0])
        states = by_name(est.update())
        speeds.append(np.linalg.norm(states["soup_can"].linear))
        assert states["tuna_can"].source == OBSERVED
        np.testing.assert_allclose(states["tuna_can"].pos, [seen_x, 0.0, z])
    return max(speeds), states["soup_can"].pos[0] - seen_x, touching


def test_reacquisition_snaps_without_throwing_the_neighbours():
    gentle, distance, touching = reacquire_overlapping(timeconst=0.2)
    hard, _, _ = reacquire_overlapping(timeconst=0.02)  # the model's own: no softening
    # With the model's own contacts, MuJoCo throws the soup can out of a 2 cm overlap at about
    # 0.25 m/s; softened, it is pushed out at well under half that speed, to touching (less
    # MuJoCo's soft-contact resting overlap of about a millimetre) within 0.8 s.
    assert gentle < 0.5 * hard and gentle < 0.12
    assert touching - 0.002 < distance < touching + 0.003


def test_the_same_inputs_give_the_same_estimates():
    results = []
    for _ in range(2):
        scene, episode = push_episode()
        est = PhysicsEstimator(scene)

        def on_mocap(t, readings, est=est):
            for r in readings:
                est.add_measurement(t, r.name, r.pos, r.quat, r.valid and r.name != "tuna_can")

        episode.run(lambda t, q, qd, est=est: est.add_joint_state(t, q, qd), on_mocap,
                    lambda tick, est=est: est.update(tick.time), 60.0, duration=3.0)
        results.append(np.array([e.pos for e in est.estimates]))
    np.testing.assert_array_equal(results[0], results[1])


def test_a_long_gap_is_not_integrated():
    est = PhysicsEstimator(two_cans(), EstimatorConfig(max_gap=0.5))
    est.add_joint_state(0.01, panda.HOME_QPOS)
    est.update()
    steps = est.steps
    est.add_joint_state(100.0, panda.HOME_QPOS)
    est.update()
    assert est.steps == steps and est.time == 100.0
    mujoco.mj_forward(est.model, est.data)  # the model is still sound
    assert np.all(np.isfinite(est.data.qpos))


def test_hidden_objects_that_nothing_touches_stay_where_they_were_seen():
    """Scene 1 has a soup can lying across two others. Its neighbours are seen with 0.3 mm of
    mocap noise: set to every noisy pose with finite-difference velocities, they jostled the
    hidden can off by 2.2 mm in 1.5 s. At rest they hold the mean of their measurements, and
    the hidden can, which nothing moving touches, stays where it was seen."""
    scene = generate_scene(1)
    est = PhysicsEstimator(scene)
    rng = np.random.default_rng(0)
    truth = {p.name: np.asarray(p.pos) for p in scene.placed_objects}
    t = 0.0
    for k in range(240):
        t = (k + 1) / 120.0
        est.add_joint_state(t, panda.HOME_QPOS)
        for p in scene.placed_objects:
            hidden = p.name == "soup_can" and k >= 60
            est.add_measurement(t, p.name, truth[p.name] + rng.normal(0.0, 3e-4, 3),
                                np.asarray(p.quat), not hidden)
        if k % 2:
            est.update()
    soup = by_name(est.update())["soup_can"]
    assert soup.source == PREDICTED and soup.time_since_seen > 1.4
    assert np.linalg.norm(soup.pos - truth["soup_can"]) < 5e-4
