"""Faults injected into the running graph (every node its own process, real DDS): nodes killed
mid-run and restarted, a mocap blackout, an MPC cycle that overruns, the recorder killed.

One graph serves the module; each test resets the scene (a packed run would leave the held
object on the base), starts a /pack_object run, injects its fault at INSERT
(or, as the MPC does not reliably get there on generated scenes, a fixed sim time into the
run) and asserts what the other nodes do. None depends on the packing succeeding.
"""

from __future__ import annotations

import math
import signal
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from fault_injection import (
    GOAL_DONE,
    TERMINAL,
    fault_graph_fixture,
    rerun_after_a_dds_deadlock,
)
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from planner_answers import uniform_samples
from rosbags.rosbag2 import Reader
from ruamel.yaml import YAML

from packitin_core import panda
from packitin_core.ros_util import call_service
from packitin_msgs.msg import ObjectState, RobotStatus, TaskStatus

SCRIPTS = Path(__file__).resolve().parent.parent / "bringup_scripts"
sys.path.insert(0, str(SCRIPTS))
import recorder  # noqa: E402

COMMAND_TIMEOUT = 0.25  # s, hardware.yaml's controller.command_timeout
STATE_TIMEOUT = 0.25    # s, mpc.yaml's state_timeout
INSERT_OR_AFTER = 2.0   # s of sim time into a run: the fault is injected at INSERT or then


@pytest.fixture(scope="module")
def faults(request, tmp_path_factory):
    yield from fault_graph_fixture(request, tmp_path_factory)


@pytest.fixture
def g(faults):
    faults.restore()
    yield faults
    restarted = faults.restore()
    assert not restarted, f"{restarted} died during the test"


def start_run(g, time_limit: float):
    """Reset the scene, plan, send the goal and wait for its first plans; (goal handle, sim
    time of the goal)."""
    w = g.watch
    models = lambda: g.processes.log_text("mpc").count(": model with ")
    before = models()
    w.reset_scene()
    # The reset scene has the same id as the last: a goal the MPC accepted before the new /scene
    # reached it (a loaded machine) is aborted when it does, "the scene changed".
    w.local.wait_for(lambda: models() > before, 60.0, "the MPC's model of the reset scene")
    plan = w.plan()
    assert plan.success, plan.message
    t0 = w.sim_time
    handle = w.send_goal(plan, time_limit)
    w.local.wait_for(lambda: len(w.plans_since(t0)) >= 2, 60.0, "plans of the new goal")
    return handle, t0


def wait_insert_or(g, t0: float, seconds: float = INSERT_OR_AFTER) -> bool:
    """Until the MPC reports INSERT or `seconds` of sim time passed; True if at INSERT."""
    w = g.watch
    w.local.wait_for(lambda: w.stage() == TaskStatus.STAGE_INSERT or w.sim_time > t0 + seconds
                     or (w.task and w.task[-1].outcome != TaskStatus.OUTCOME_RUNNING), 120.0,
                     "INSERT or the time into the run")
    return w.stage() == TaskStatus.STAGE_INSERT


def end_run(g, handle, cancel: bool = True):
    """Cancel (or await) the goal; the result, which must be a clear, terminal outcome."""
    if cancel:
        handle.cancel_goal_async()
    response = g.watch.result(handle)
    assert response.status in GOAL_DONE
    assert response.result.outcome in TERMINAL, response.result
    return response


def assert_arm_holds(g, t0: float, seconds: float = 1.0) -> None:
    """From sim time t0 on, the arm holds: it settles (a hold that begins in motion or in
    contact gives a little, through the PD's compliance) and then stays put."""
    w = g.watch
    w.local.wait_for(lambda: w.joints and w.joints[-1][0] > t0 + seconds, 60.0,
                     "joint states of the hold")
    samples = w.joints_between(t0, t0 + seconds)
    assert len(samples) > 10
    q = np.array([s[1] for s in samples])
    drift = np.abs(q - q[0]).max()
    # A hold at the last good cycle's position (stale object states) moves the arm back by a
    # few centiradians; a robot that did not hold would follow its plan much further.
    assert drift < 0.1, (f"the arm moved {drift:.4f} rad while it should hold\n"
                         + timeline(g, t0 - 2.0, t0 + seconds))
    end = np.array([s[1] for s in samples if s[0] > t0 + 0.6 * seconds])
    settled = np.abs(end - end[-1]).max()
    # Pressed against an object, the PD's compliance lets the arm creep by a few mrad.
    assert settled < 0.015, (f"the arm still moved {settled:.4f} rad at the end of the hold\n"
                             + timeline(g, t0 - 2.0, t0 + seconds))


def timeline(g, t0: float, t1: float) -> str:
    """What the graph did between sim times t0 and t1, for a failure's message: commands as
    they arrived (sim time, stamp, points, first point), statuses, stage changes and the joints
    every 0.1 s."""
    w = g.watch
    rows = []
    for t, m in list(w.trajectories):
        if t0 <= t <= t1:
            kind = "hold" if len(m.points) == 1 else f"plan({len(m.points)})"
            q = np.round(m.points[0].positions, 3).tolist() if m.points else []
            rows.append((t, f"{t:8.3f} {kind:9s} stamp {_stamp(m):8.3f} q0 {q}"))
    for stamp, mode, fault in w.statuses_since(t0):
        if stamp <= t1:
            rows.append((stamp, f"{stamp:8.3f} status mode {mode} fault {fault!r}"))
    stage = None
    for m in list(w.task):
        stamp = _stamp(m)
        if t0 <= stamp <= t1 and (m.stage, m.outcome) != stage:
            stage = (m.stage, m.outcome)
            rows.append((stamp, f"{stamp:8.3f} task stage {m.stage} outcome {m.outcome} "
                        f"distance {m.distance_to_goal:.3f} {m.message!r}"))
    last = -math.inf
    for stamp, q, qd, effort in w.joints_between(t0, t1):
        if stamp - last >= 0.1:
            last = stamp
            rows.append((stamp, f"{stamp:8.3f} joints q {np.round(q, 3).tolist()} "
                        f"|qd| {np.abs(qd).max():.3f} tau {np.round(effort, 1).tolist()}"))
    rows.sort(key=lambda r: r[0])
    return "\n".join(r[1] for r in rows)


def _stamp(msg) -> float:
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9


def first_hold_after(g, t: float, timeout: float = 30.0) -> float:
    """The stamp of the first /robot_status HOLDING after sim time t."""
    w = g.watch
    holding = lambda: [s for s in w.statuses_since(t) if s[1] == RobotStatus.MODE_HOLDING]
    w.local.wait_for(lambda: holding(), timeout, "the hardware to report HOLDING")
    return holding()[0][0]


# ---- node death and restart ------------------------------------------------------------------
@rerun_after_a_dds_deadlock
def test_mpc_killed_mid_insert_the_robot_holds_and_a_restarted_mpc_runs_to_an_outcome(g):
    w = g.watch
    handle, t0 = start_run(g, time_limit=30.0)
    at_insert = wait_insert_or(g, t0)
    t_kill = w.sim_time
    g.kill("mpc", signal.SIGKILL)
    # The hardware holds within its command timeout of the last plan's arrival (itself within
    # the command timeout of the plan's stamp, or it was refused as stale), and keeps holding.
    # Compared by the messages' stamps: the watcher's clock can lag the graph's on a loaded
    # machine. On a busy host the MPC's last plans can come too late (refused as stale), and
    # then the hardware was holding before the kill: its first HOLDING after the kill is the
    # next status (50 Hz).
    held_at = first_hold_after(g, t_kill)
    last_plan = max(_stamp(p) for p in w.plans_since(t0))
    assert held_at - max(last_plan, t_kill) <= 2 * COMMAND_TIMEOUT + 0.03, (
        f"HOLDING at {held_at:.3f} s, last plan stamped {last_plan:.3f} s, killed at "
        f"{t_kill:.3f} s")
    assert_arm_holds(g, held_at + 0.3)
    late = [_stamp(p) for p in w.plans_since(t0) if _stamp(p) > held_at]
    assert not late, f"plans after the MPC died, stamped {late} (hold at {held_at:.3f} s)"

    g.start("mpc")
    t_restart = w.sim_time
    response = w.plan()
    assert response.success, response.message
    handle = w.send_goal(response, time_limit=1.5)  # the run resumes with a new goal
    result = end_run(g, handle, cancel=False)
    assert w.plans_since(t_restart), "the restarted MPC published no plan"
    print(f"MPC killed {'at INSERT' if at_insert else f'{INSERT_OR_AFTER} s into the run'}; "
          f"hold {held_at - t_kill:.3f} s of sim time after the kill; after the restart: "
          f"{result.result.message}")


@rerun_after_a_dds_deadlock
def test_estimator_killed_the_mpc_holds_and_resumes_when_it_is_back(g):
    w = g.watch
    handle, t0 = start_run(g, time_limit=60.0)
    wait_insert_or(g, t0)
    t_kill = w.sim_time
    g.kill("estimator", signal.SIGKILL)
    # Object states go stale: the MPC skips its cycles and holds the last good position. When
    # is taken from the messages' stamps (sim time), never from the watcher's clock, which can
    # lag the graph's by a second on a loaded machine: the estimator's last object states, and
    # the first hold from a joint state state_timeout newer than those (a hold for another
    # reason, a late joint state, can come earlier, and plans after it).
    last_states = lambda: max(t for t, _ in list(w.estimates))
    stale_holds = lambda: [h for h in w.holds_since(t_kill)
                           if _stamp(h) >= last_states() + STATE_TIMEOUT]
    w.local.wait_for(lambda: stale_holds() and w.joints[-1][0] > _stamp(stale_holds()[0]) + 0.5,
                     30.0, "the MPC's hold")
    t_dead, t_stale = last_states(), _stamp(stale_holds()[0])
    # The hold is at the last good cycle's position (mpc_node): the arm goes back there and
    # stays.
    assert_arm_holds(g, t_stale + 0.8)
    hold = np.array(w.holds_since(t_kill)[-1].points[0].positions)
    assert np.abs(w.joints[-1][1] - hold).max() < 0.05  # within the PD's give in contact
    # No plan from a joint state more than state_timeout newer than the last object states
    # (the MPC compares the two stamps; 1 ms for their rounding).
    stale = [_stamp(p) for p in w.plans_since(t0) if _stamp(p) > t_dead + STATE_TIMEOUT + 0.001]
    assert not stale, (f"plans from stale object states, stamped {stale} (the last object "
                       f"states at {t_dead:.3f} s)")

    g.start("estimator")
    t_restart = w.sim_time
    w.local.wait_for(lambda: any(t > t_restart for t, _ in list(w.estimates)), 60.0,
                     "estimates from the restarted estimator")
    w.local.wait_for(lambda: len(w.plans_since(t_restart)) >= 3, 60.0,
                     "the MPC to resume the same goal")
    response = end_run(g, handle)
    assert response.result.outcome == TaskStatus.OUTCOME_ABORTED  # canceled: a clear outcome
    # Silent for longer than 3 s, the MPC subscribed to the object states anew (once in CI it
    # never received the restarted estimator's states on its first subscription).
    w.local.wait_for(lambda: "no message on /estimator/objects for 3 s: subscribed anew"
                     in g.processes.log_text("mpc"), 10.0, "the MPC's resubscription warning")


@rerun_after_a_dds_deadlock
def test_planner_killed_the_run_goes_on_and_a_restarted_planner_answers(g):
    w = g.watch
    handle, t0 = start_run(g, time_limit=60.0)
    wait_insert_or(g, t0)
    g.kill("planner", signal.SIGKILL)
    t_kill = w.sim_time
    w.local.wait_for(lambda: len(w.plans_since(t_kill)) >= 5, 60.0,
                     "the MPC to go on without the planner")
    from packitin_msgs.srv import PlanPlacement

    with pytest.raises(TimeoutError):  # nobody answers (the old endpoint may linger)
        call_service(w.planner, PlanPlacement.Request(num_samples=4), timeout=3.0)

    g.start("planner")
    deadline = time.monotonic() + 90.0
    while True:  # until it has the scene and a state again
        try:
            response = call_service(w.planner, PlanPlacement.Request(
                num_samples=16, settle_steps=16, seed=1), timeout=8.0)
            if response.success or "no object states" not in response.message:
                break
        except TimeoutError:
            pass
        assert time.monotonic() < deadline, ("the restarted planner never answered; its log:\n"
                                             + g.processes.log_text("planner")[-3000:])
        time.sleep(0.3)
    assert response.success, response.message
    assert uniform_samples(response) == 16 and response.pack_pose.header.frame_id == "world"
    p = response.pack_pose.pose.position
    assert abs(p.x - 0.55) < 0.12 and abs(p.y) < 0.14 and 0.0 < p.z < 0.2  # in the crate
    end_run(g, handle)


# ---- perception blackout ---------------------------------------------------------------------
@rerun_after_a_dds_deadlock
def test_a_2_s_mocap_blackout_is_predicted_through_and_the_run_ends_with_an_outcome(g):
    w = g.watch
    handle, t0 = start_run(g, time_limit=8.0)
    wait_insert_or(g, t0, 1.5)
    w.set_blackout(True)
    try:
        w.wait_sim(2.0)
    finally:
        w.set_blackout(False)
    w.wait_sim(0.3)
    # The blackout as the hardware published it: from its first all-invalid frame to its last.
    frames = list(w.frames)
    dark = [t for t, valid in frames if not any(valid)]
    assert dark, "no frame of the blackout"
    t_on, t_off = dark[0], dark[-1]
    assert t_off - t_on > 1.5
    assert all(not any(valid) for t, valid in frames if t_on <= t <= t_off), "a body was seen"
    lost = [(t, s) for t, s in list(w.estimates) if t_on + 0.2 < t <= t_off]
    before = [t for t, _ in list(w.estimates) if t_on - 2.0 < t < t_on]
    print(f"estimates: {len(before) / 2.0:.1f} Hz before the blackout, "
          f"{len(lost) / (t_off - t_on - 0.25):.1f} Hz during it")
    assert len(lost) >= 5, "the estimator stopped publishing"
    for t, states in lost:  # every body predicted, with a finite pose, seen before the blackout
        for name, (source, pos, seen) in states.items():
            assert source == ObjectState.SOURCE_PREDICTED, (t, name)
            assert np.all(np.isfinite(pos)), (t, name)
            assert t - seen <= t_on + 0.05, (t, name, seen)
    plans = [m for m in w.plans_since(t_on) if _stamp(m) < t_off]
    assert len(plans) >= 3, "the MPC stopped during the blackout"
    g.assert_all_alive()
    w.local.wait_for(lambda: any(t > t_off + 0.2 and all(
        s[0] == ObjectState.SOURCE_OBSERVED for s in states.values())
        for t, states in list(w.estimates)), 30.0, "every body observed again")
    response = end_run(g, handle, cancel=False)  # the outcome, whatever it is, is recorded
    print(f"after a {t_off - t_on:.2f} s blackout: outcome {response.result.outcome}: "
          f"{response.result.message}")


# ---- deadline overrun ------------------------------------------------------------------------
@rerun_after_a_dds_deadlock
def test_an_mpc_cycle_of_500_ms_the_hardware_holds_the_plan_or_position(g):
    w = g.watch
    handle, t0 = start_run(g, time_limit=60.0)
    wait_insert_or(g, t0, 1.5)
    t_freeze = w.sim_time
    g.freeze("mpc", 0.5)  # every MPC thread stops mid-cycle: a 500 ms overrun, seen from outside
    t_thaw = w.sim_time
    w.local.wait_for(lambda: len(w.plans_since(t_thaw)) >= 3, 60.0, "plans after the overrun")
    # What the hardware may follow in the window: the last plan stamped before the freeze and
    # any stamped in it (published as the MPC stopped: the watcher can get it after t_freeze).
    plans = [m for _, m in list(w.trajectories) if len(m.points) > 1 and _stamp(m) <= t_thaw]
    before = [m for m in plans if _stamp(m) <= t_freeze][-1:]
    followed = before + [m for m in plans if _stamp(m) > t_freeze]
    planned = np.array([p.positions for m in followed for p in m.points])
    low, high = planned.min(axis=0), planned.max(axis=0)
    during = w.joints_between(t_freeze, t_thaw)
    assert len(during) > 10
    q_start = during[0][1]
    low, high = np.minimum(low, q_start), np.maximum(high, q_start)
    # rad of PD tracking error: a freeze in PRE-PACK's first swing once overshot the plans' range
    # by 30.05 mrad on CI, and by 50.3 mrad on another run (joint 7, kp 60, in PRE-PACK's turn);
    # an arm that kept PRE-PACK's speeds (up to 2 rad/s) through the 0.5 s would end about 1 rad
    # beyond them.
    tolerance = 0.1
    for stamp, q, _, _ in during:  # never beyond what the last plan (or the hold) says
        assert np.all(q > low - tolerance) and np.all(q < high + tolerance), (
            f"at {stamp:.3f} q {np.round(q, 3).tolist()} beyond the plans' range "
            f"{np.round(low, 3).tolist()} .. {np.round(high, 3).tolist()} (freeze "
            f"{t_freeze:.3f}-{t_thaw:.3f} by the watcher's clock)\n"
            + timeline(g, t_freeze - 3.0, t_thaw + 1.0))
    # The cycle that was frozen publishes a plan for a state 0.5 s old: refused as stale (an
    # age by the watcher's lagging clock is at most the hardware's), and the arm holds.
    after = [(t, m) for t, m in list(w.trajectories) if t > t_thaw - 0.05 and len(m.points) > 1]
    if any(t - _stamp(m) > COMMAND_TIMEOUT + 0.05 for t, m in after):
        assert "trajectory rejected, keeping the last valid command: stale" in g.processes.log_text(
            "hardware")
    # The hold, by stamps alone: the gap the freeze made in the MPC's commands, (s_a, s_b). A
    # command is accepted only within COMMAND_TIMEOUT of its stamp and tracked for
    # COMMAND_TIMEOUT after it came: the hardware holds by s_a + 2 COMMAND_TIMEOUT, and once
    # it holds after s_a + COMMAND_TIMEOUT, nothing it may accept comes before s_b, whatever
    # arrives meanwhile (the frozen cycle's plan among it).
    w.local.wait_for(lambda: any(_stamp(m) > t_thaw + 1.5 for m in w.plans_since(t_thaw)),
                     60.0, "plans stamped 1.5 s after the thaw")
    commands = sorted(_stamp(m) for _, m in list(w.trajectories)
                      if t_freeze - 1.0 <= _stamp(m) <= t_thaw + 1.5)
    gap = int(np.argmax(np.diff(commands)))
    s_a, s_b = commands[gap], commands[gap + 1]
    w.local.wait_for(lambda: w.statuses and w.statuses[-1][0] > s_b, 30.0, "statuses")
    modes = [(stamp, mode) for stamp, mode, _ in w.statuses_since(s_a) if stamp < s_b]
    holds = [stamp for stamp, mode in modes if mode == RobotStatus.MODE_HOLDING]
    print(f"commands' gap {s_a:.3f}-{s_b:.3f}, holding from "
          f"{holds[0] if holds else math.nan:.3f} (freeze {t_freeze:.3f}-{t_thaw:.3f} by the "
          "watcher's clock)")
    if s_b - s_a > 2 * COMMAND_TIMEOUT + 0.03:  # (+ a status period and rounding)
        assert holds, "no hold while the MPC was frozen\n" + timeline(g, s_a - 0.5, s_b + 0.5)
    if holds:
        hold_from = max(holds[0], s_a + COMMAND_TIMEOUT + 0.03)
        assert all(mode == RobotStatus.MODE_HOLDING for stamp, mode in modes
                   if stamp >= hold_from), (
            f"not holding between {hold_from:.3f} and {s_b:.3f}: the hardware followed a command "
            "it should have refused\n" + timeline(g, s_a - 0.5, s_b + 0.5))
        held = np.array([j[1] for j in w.joints_between(hold_from + 0.1, s_b)])
        if len(held) > 1:  # settled (a hold may begin in motion): still
            assert np.abs(held - held[0]).max() < 0.01, (
                "the arm moved while holding\n" + timeline(g, s_a - 0.5, s_b + 0.5))
    end_run(g, handle)


# ---- recording -------------------------------------------------------------------------------
def _start_recorder(g, bag: Path):
    """Start the recorder and wait until it records the graph's main topics (from its log: a
    killed recorder's subscriptions linger in the ROS graph for a while)."""
    g.processes.start("recorder", [sys.executable, str(SCRIPTS / "recorder.py"), "--out",
                                   str(bag), "--flush-period", "0.3", "--custom", "fault=test"])
    log = lambda: g.processes.log_text("recorder")
    g.watch.local.wait_for(lambda: all(f"recording {t} [" in log() for t in (
        "/joint_states", "/scene", "/estimator/objects", "/mpc/status", "/joint_trajectory")),
        60.0,
        "the recorder to subscribe to the graph's topics")


def _read_back(bag: Path) -> Counter:
    """Per-topic counts of a complete bag; metadata, rosbags and mcap must agree."""
    info = YAML(typ="safe").load((bag / "metadata.yaml").read_text())[
        "rosbag2_bagfile_information"]
    meta = {t["topic_metadata"]["name"]: t["message_count"]
            for t in info["topics_with_message_count"]}
    assert info["message_count"] == sum(meta.values())
    typestore = recorder.make_typestore()
    counts, stamps = Counter(), []
    with Reader(bag) as reader:
        for connection, timestamp, data in reader.messages():
            typestore.deserialize_cdr(data, connection.msgtype)
            counts[connection.topic] += 1
            stamps.append(timestamp)
    assert {k: v for k, v in counts.items()} == {k: v for k, v in meta.items() if v}
    with open(next(bag.glob("*.mcap")), "rb") as f:
        decoded = Counter(channel.topic for _, channel, _, _ in make_reader(
            f, decoder_factories=[DecoderFactory()]).iter_decoded_messages())
    assert decoded == counts
    if stamps:  # the metadata's time span is the messages'
        assert info["starting_time"]["nanoseconds_since_epoch"] == min(stamps)
        assert info["duration"]["nanoseconds"] == max(stamps) - min(stamps)
    return counts


def _wait_until_flushed(bag: Path, topics, timeout: float = 30.0) -> None:
    """Until the bag's file holds a flushed message of every topic (a fixed 2 s was too short
    for discovery and the first chunk on a busy machine)."""
    deadline = time.monotonic() + timeout
    seen: set[str] = set()
    while time.monotonic() < deadline:
        for path in bag.glob("*.mcap"):
            _, channels, messages = recorder.scan_mcap(path)
            seen = {channels[m.channel_id].topic for m in messages if m.channel_id in channels}
        if set(topics) <= seen:
            return
        time.sleep(0.25)
    pytest.fail(f"the recorder flushed no message of {sorted(set(topics) - seen)} in "
                f"{timeout:.0f} s")


@rerun_after_a_dds_deadlock
def test_recorder_killed_mid_run_reads_back_up_to_its_last_flushed_chunk(g, tmp_path):
    bag = tmp_path / "killed"
    handle, _ = start_run(g, time_limit=60.0)
    _start_recorder(g, bag)
    topics = ("/joint_states", "/clock", "/mocap/frames", "/estimator/objects", "/scene")
    _wait_until_flushed(bag, topics)
    g.kill("recorder", signal.SIGKILL)
    _, _, scanned = recorder.scan_mcap(next(bag.glob("*.mcap")))
    if recorder.bag_is_complete(bag):  # killed between two checkpoints
        counts = _read_back(bag)
    else:  # killed during a checkpoint: the complete records are recovered
        counts = _read_back(recorder.recover_bag(bag))
    assert sum(counts.values()) == len(scanned)
    for topic in topics:
        assert counts[topic] > 0, topic
    end_run(g, handle)


@rerun_after_a_dds_deadlock
def test_recorder_stopped_with_sigint_mid_run_leaves_a_complete_bag(g, tmp_path):
    bag = tmp_path / "stopped"
    topics = ("/joint_states", "/joint_trajectory", "/mpc/status", "/scene")
    handle, _ = start_run(g, time_limit=60.0)
    _start_recorder(g, bag)
    # Subscribed is not matched: on a loaded machine the MPC's writers can take seconds to
    # match a new reader (once in CI the bag of a SIGINT after 5 plans had none of the MPC's).
    _wait_until_flushed(bag, topics, timeout=60.0)
    # Mid-run: a few more plans while it records (a wait in sim time, not a fixed sleep).
    w, t_recording = g.watch, g.watch.sim_time
    w.local.wait_for(lambda: len(w.plans_since(t_recording + 0.5)) >= 5, 60.0,
                     "plans while the recorder records")
    assert g.processes.stop("recorder", signal.SIGINT, timeout=30.0) == 0, \
        g.processes.log_text("recorder")
    assert recorder.bag_is_complete(bag)
    counts = _read_back(bag)
    for topic in topics:
        assert counts[topic] > 0, topic
    assert counts["/scene"] == 1
    end_run(g, handle)


@rerun_after_a_dds_deadlock
def test_the_joint_limits_hold_throughout(g):
    """Over everything above: no joint state ever beyond the limits (holds included)."""
    joints = list(g.watch.joints)
    q = np.array([j[1] for j in joints])
    effort = np.array([j[3] for j in joints])
    # MuJoCo's joint limits are soft constraints: pushed against one, a joint may pass it by a
    # little (no command beyond the limits is accepted: test_faults_hardware).
    beyond = np.any((q < panda.JOINT_LOWER - 0.02) | (q > panda.JOINT_UPPER + 0.02), axis=1)
    if beyond.any():
        first = int(np.argmax(beyond))
        stamp = joints[first][0]
        pytest.fail(f"{int(beyond.sum())} joint states beyond the limits, the first at "
                    f"{stamp:.3f}: q {np.round(q[first], 3).tolist()}\n"
                    + timeline(g, stamp - 3.0, stamp + 0.5))
    assert np.all(np.abs(effort) <= panda.TORQUE_LIMITS + 1e-9)
