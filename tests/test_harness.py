"""The test harness itself: isolation settings, and processes that are always cleaned up."""

import os
import signal
import sys
import time

from std_msgs.msg import String

import ros_isolation


def test_this_run_is_isolated():
    assert os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    domain = int(os.environ["ROS_DOMAIN_ID"])
    assert ros_isolation.DOMAIN_ID_RANGE[0] <= domain <= ros_isolation.DOMAIN_ID_RANGE[1]


def test_isolated_env_overrides_the_callers_discovery_settings():
    env = ros_isolation.isolated_ros_env(
        {"ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET", "ROS_LOCALHOST_ONLY": "0"}, domain_id=17)
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    assert env["ROS_DOMAIN_ID"] == "17"
    assert "ROS_LOCALHOST_ONLY" not in env
    assert sys.prefix in env["AMENT_PREFIX_PATH"].split(os.pathsep)


def test_in_process_graph_delivers_messages(in_process_graph):
    received = []
    listener = in_process_graph.create_node("listener")
    listener.create_subscription(String, "chatter", lambda m: received.append(m.data), 10)
    talker = in_process_graph.create_node("talker")
    publisher = talker.create_publisher(String, "chatter", 10)
    in_process_graph.wait_for(lambda: publisher.get_subscription_count() > 0, 10, "discovery")
    publisher.publish(String(data="hello"))
    in_process_graph.wait_for(lambda: received, 10, "the message")
    assert received == ["hello"]


def test_node_processes_are_killed_with_their_children(tmp_path):
    """A process that ignores SIGINT, and its child, are both gone after stop_all."""
    script = ("import signal, subprocess, sys, time\n"
              "signal.signal(signal.SIGINT, signal.SIG_IGN)\n"
              "child = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)'])\n"
              "print(child.pid, flush=True)\n"
              "time.sleep(60)\n")
    processes = ros_isolation.NodeProcesses(ros_isolation.isolated_ros_env(), tmp_path)
    with processes:
        leader = processes.start("stubborn", [sys.executable, "-c", script])
        deadline = time.monotonic() + 10
        while not processes.log_text("stubborn").strip():
            assert time.monotonic() < deadline, "the test process did not start its child"
            time.sleep(0.05)
        child_pid = int(processes.log_text("stubborn").split()[0])
    assert leader.poll() is not None
    deadline = time.monotonic() + 5
    while _is_running(child_pid):
        assert time.monotonic() < deadline, "the child of a stopped process is still running"
        time.sleep(0.05)


def _is_running(pid: int) -> bool:
    """True unless the process is gone or a zombie (dead, waiting for its parent to reap it)."""
    try:
        with open(f"/proc/{pid}/stat") as stat:
            state = stat.read().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return False
    return state not in ("Z", "X")


def test_stop_returns_the_exit_code_of_a_clean_shutdown(tmp_path):
    processes = ros_isolation.NodeProcesses(ros_isolation.isolated_ros_env(), tmp_path)
    with processes:
        processes.start("sleeper", [sys.executable, "-c",
                                    "import time\ntry:\n time.sleep(60)\n"
                                    "except KeyboardInterrupt:\n raise SystemExit(3)"])
        time.sleep(2.0)  # past the interpreter's start-up, into the try block
        assert processes.stop("sleeper", signal.SIGINT, timeout=15.0) == 3


def _dead(pid: int) -> bool:
    """Gone, or a zombie waiting for init to reap it."""
    try:
        with open(f"/proc/{pid}/stat") as stat:
            return stat.read().rsplit(")", 1)[1].split()[0] == "Z"
    except FileNotFoundError:
        return True


def test_nodes_stop_when_the_process_that_started_them_is_killed(tmp_path):
    """A parent killed outright (SIGKILL, as a test's timeout does) leaves no orphans: the
    kernel sends its node processes SIGINT."""
    import subprocess

    owner = subprocess.Popen(
        [sys.executable, "-c",
         "import sys, time; sys.path.insert(0, sys.argv[1]); import ros_isolation; "
         "procs = ros_isolation.NodeProcesses({}, sys.argv[2]); "
         "print(procs.start('sleeper', ['sleep', '60']).pid, flush=True); time.sleep(60)",
         os.path.dirname(ros_isolation.__file__), str(tmp_path)],
        stdout=subprocess.PIPE, text=True)
    try:
        child = int(owner.stdout.readline())
        assert not _dead(child)
        owner.kill()
        owner.wait(5)
        deadline = time.monotonic() + 5.0
        while not _dead(child) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert _dead(child), "the node process outlived the process that started it"
    finally:
        owner.kill()
        try:
            os.kill(child, signal.SIGKILL)
        except (ProcessLookupError, UnboundLocalError):
            pass


class _GraphAfterAFailure:
    """What rerun_after_a_dds_deadlock asks of the fault graph, with the deadlock's finding
    given: the finding itself is gdb's (FaultGraph.dds_deadlocked)."""

    def __init__(self, tmp_path, stuck: dict[str, str]):
        self.processes = type("Processes", (), {"log_dir": tmp_path})()
        self.stuck, self.restarts = stuck, 0

    def dds_deadlocked(self):
        return self.stuck

    def restart_all(self):
        self.restarts += 1


def test_a_fault_test_runs_again_only_after_the_dds_deadlock(tmp_path):
    import pytest
    from fault_injection import SHM_DEADLOCK, rerun_after_a_dds_deadlock

    runs = []

    @rerun_after_a_dds_deadlock
    def fails_once(g, tmp_path):
        runs.append(tmp_path)
        assert len(runs) > 1, "the first run fails"

    g = _GraphAfterAFailure(tmp_path, {"hardware": f"#5 {SHM_DEADLOCK}()"})
    with pytest.warns(UserWarning, match="run again on a new graph"):
        fails_once(g, tmp_path=tmp_path)
    assert g.restarts == 1 and runs == [tmp_path, tmp_path / "rerun"]
    assert list(tmp_path.glob("hardware_dds_deadlock_*.stacks.txt"))

    # Without the deadlock, or failing again after the rerun, the failure stands.
    runs.clear()
    with pytest.raises(AssertionError, match="the first run fails"):
        fails_once(_GraphAfterAFailure(tmp_path, {}), tmp_path=tmp_path)
    assert len(runs) == 1

    @rerun_after_a_dds_deadlock
    def always_fails(g):
        raise AssertionError("broken")

    with pytest.warns(UserWarning), pytest.raises(AssertionError, match="broken"):
        always_fails(_GraphAfterAFailure(tmp_path / "rerun", {"mpc": SHM_DEADLOCK}))
