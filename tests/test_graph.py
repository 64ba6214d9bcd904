"""The whole graph starts, answers and stops cleanly, as processes and in one process."""

import os
import signal
import time

import graph
from planner_answers import uniform_samples

from packitin_msgs.srv import PlanPlacement


def _process_groups_alive(pids) -> list[int]:
    alive = []
    for pid in pids:
        try:
            os.killpg(pid, 0)
            alive.append(pid)
        except ProcessLookupError:
            pass
    return alive


def test_the_graph_of_processes_comes_up_plans_and_stops_without_orphans(process_graph):
    graph.start_processes(process_graph.processes, {"hardware": {"scene_seed": 4}})
    pids = list(process_graph.processes.running().values())
    assert set(process_graph.processes.running()) == {"hardware", "estimator", "planner", "mpc"}
    graph.wait_until_up(process_graph.local.context, timeout=90.0)
    client_node = process_graph.local.create_node("graph_probe")
    client = client_node.create_client(PlanPlacement, "/plan_placement")
    response = process_graph.local.call(client, PlanPlacement.Request(num_samples=50), 60.0)
    assert response.success, response.message
    assert uniform_samples(response) == 50
    process_graph.processes.stop_all(timeout=10.0)
    deadline = time.monotonic() + 10
    while _process_groups_alive(pids) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not _process_groups_alive(pids), "a node (or a child of one) outlived the graph"


def test_the_graph_in_one_process_comes_up_and_answers(in_process_graph):
    nodes = graph.start_in_process(in_process_graph.context, {"hardware": {"scene_seed": 4}})
    for node in nodes:
        in_process_graph.add(node)
    graph.wait_until_up(in_process_graph.context, timeout=90.0)
    probe = in_process_graph.create_node("graph_probe")
    client = probe.create_client(PlanPlacement, "/plan_placement")
    response = in_process_graph.call(client, PlanPlacement.Request(num_samples=50), 60.0)
    assert response.success, response.message
    services = {name for name, _ in probe.get_service_names_and_types()}
    assert "/pack_object/_action/send_goal" in services  # the MPC's action server


def test_overrides_for_a_node_the_graph_does_not_have_are_refused(process_graph):
    try:
        graph.start_processes(process_graph.processes, {"hardwear": {"scene_seed": 1}})
    except ValueError as error:
        assert "hardwear" in str(error)
    else:
        raise AssertionError("an unknown node name was accepted")
    assert not process_graph.processes.running()


def test_ctrl_c_stops_the_bringup_script(tmp_path):
    import subprocess
    import sys

    import ros_isolation

    script = os.path.join(os.path.dirname(graph.__file__), "graph.py")
    proc = subprocess.Popen([sys.executable, script, "--logs", str(tmp_path / "logs")],
                            env=ros_isolation.isolated_ros_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + 90
        line = ""
        while "graph up" not in line:
            line = proc.stdout.readline()
            assert line or proc.poll() is None, "the bringup script exited early"
            assert time.monotonic() < deadline, "the graph did not come up"
        os.killpg(proc.pid, signal.SIGINT)
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    logs = sorted(p.stem for p in (tmp_path / "logs").glob("*.log"))
    assert logs == ["estimator", "hardware", "mpc", "planner"]
    for log in (tmp_path / "logs").glob("*.log"):  # every node ended cleanly, not in a crash
        assert "Traceback" not in log.read_text(), f"{log.name}:\n{log.read_text()[-2000:]}"


def test_the_robot_target_runs_the_same_nodes_over_the_bridge_on_the_wall_clock():
    """One YAML (config/graph.yaml) starts the simulated graph and the robot's the same way."""
    sim, robot = graph.graph_nodes("sim"), graph.graph_nodes("robot")
    assert [s.name for s in sim] == ["hardware", "estimator", "planner", "mpc"]
    assert [s.name for s in robot] == ["franka_bridge", "estimator", "planner", "mpc"]
    for spec in sim + robot:
        assert spec.params_file.is_file(), spec
    for spec in robot:
        argv = graph.node_argv(spec, {"dry_run": True} if spec.name == "franka_bridge" else None)
        assert argv[argv.index("--params-file") + 1] == str(spec.params_file)
        assert "use_sim_time:=false" in argv, argv
    estimator = {s.name: s for s in sim}["estimator"]
    assert "use_sim_time:=true" in graph.node_argv(estimator)
    assert graph.uses_own_domain("sim") and not graph.uses_own_domain("robot")
    try:
        graph.graph_nodes("moon")
    except ValueError as error:
        assert "moon" in str(error) and "robot" in str(error)
    else:
        raise AssertionError("an unknown target was accepted")
