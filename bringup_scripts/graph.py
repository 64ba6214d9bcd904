"""Start and stop the PackItIn node graph: as separate processes, or in one process for tests.

    graph.py [--target sim|robot] [--params overrides.yaml] [--record BAG_DIR]   # Ctrl-C stops it

The graph (config/graph.yaml) is the estimator, the planner and the MPC over the hardware
emulator (`sim`, on its /clock, in a ROS domain of its own) or over the franka bridge (`robot`,
on the wall clock, in the caller's ROS_DOMAIN_ID, that of franka_ros2), and with --record the
recorder. Every node reads its package's YAML file; overrides are {node: {parameter: value}}.
The graph is up when /plan_placement answers, the /pack_object action server exists and object
estimates flow.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import ros_isolation  # noqa: E402

REPO = Path(__file__).resolve().parent.parent


GRAPH_YAML = Path(__file__).resolve().parent / "config" / "graph.yaml"
TARGETS = ("sim", "robot")


@dataclass(frozen=True)
class NodeSpec:
    name: str           # the node's name (and the key of its overrides)
    executable: str     # console script in the venv
    params_file: Path   # the package's defaults
    sim_time: bool      # runs on /clock


def graph_nodes(target: str = "sim", path: Path = GRAPH_YAML) -> tuple[NodeSpec, ...]:
    """The nodes of a target of config/graph.yaml; ValueError for an unknown target."""
    import yaml

    targets = yaml.safe_load(path.read_text())
    if target not in targets:
        raise ValueError(f"unknown target {target!r}; {path.name} has {sorted(targets)}")
    return tuple(NodeSpec(name, spec["executable"], REPO / spec["params"],
                          bool(spec["use_sim_time"]))
                 for name, spec in targets[target]["nodes"].items())


def uses_own_domain(target: str, path: Path = GRAPH_YAML) -> bool:
    """Whether a target runs in a random ROS domain of its own (else the caller's)."""
    import yaml

    return yaml.safe_load(path.read_text())[target]["domain"] == "isolated"


NODES = graph_nodes("sim")  # the simulated graph: the demo's, the benchmark's and the tests'


def _literal(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list | tuple):
        return "[" + ",".join(_literal(v) for v in value) + "]"
    return str(value)


def node_argv(spec: NodeSpec, overrides: dict | None = None) -> list[str]:
    argv = [str(Path(sys.executable).parent / spec.executable), "--ros-args",
            "--params-file", str(spec.params_file)]
    settings = dict(overrides or {})
    settings.setdefault("use_sim_time", spec.sim_time)
    for key, value in settings.items():
        argv += ["-p", f"{key}:={_literal(value)}"]
    return argv


def start_processes(processes: ros_isolation.NodeProcesses, overrides: dict | None = None,
                    record: Path | None = None, custom_data: dict | None = None,
                    nodes: tuple[NodeSpec, ...] = NODES) -> None:
    """Start every node of the graph (and the recorder) as its own process.

    custom_data: the bag's metadata custom_data entries (run id, scene, seed, method)."""
    overrides = overrides or {}
    unknown = set(overrides) - {spec.name for spec in nodes}
    if unknown:
        raise ValueError(f"overrides for unknown nodes {sorted(unknown)}; the graph has "
                         f"{[spec.name for spec in nodes]}")
    if record is not None:  # first, so that it sees everything from the start
        custom = [f"{key}={value}" for key, value in (custom_data or {}).items()]
        processes.start("recorder", [sys.executable, str(REPO / "bringup_scripts/recorder.py"),
                                     "--out", str(record), "--custom", *custom])
    for spec in nodes:
        processes.start(spec.name, node_argv(spec, overrides.get(spec.name)))


def start_in_process(context, overrides: dict | None = None) -> list:
    """The same nodes in this process (for tests): returns them; the caller spins them."""
    from rclpy.parameter import Parameter

    from packitin_estimator.estimator_node import EstimatorNode
    from packitin_mpc.mpc_node import MpcNode
    from packitin_planner.planner_node import PlannerNode
    from packitin_sim.hardware_node import HardwareNode

    overrides = overrides or {}
    classes = {"hardware": HardwareNode, "estimator": EstimatorNode, "planner": PlannerNode,
               "mpc": MpcNode}
    nodes = []
    for spec in NODES:
        settings = dict(overrides.get(spec.name) or {})
        if spec.sim_time:
            settings.setdefault("use_sim_time", True)
        parameters = [Parameter(k, value=v) for k, v in settings.items()]
        nodes.append(classes[spec.name](context=context, parameter_overrides=parameters))
    return nodes


def wait_until_up(context=None, timeout: float = 60.0, cancelled=lambda: False,
                  estimates: bool = True) -> None:
    """Block until the planner, the MPC's action and the estimator are there.

    estimates=False: do not wait for object estimates to flow (in lockstep mode sim time, and
    with it the estimator, stands still until someone steps the hardware or commands the arm).

    Watches from a node and executor of its own, destroyed afterwards: destroying a
    subscription or client of a node that another thread spins kills that executor
    (InvalidHandle in its wait set). cancelled() true: KeyboardInterrupt."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from packitin_msgs.msg import ObjectStateArray
    from packitin_msgs.srv import PlanPlacement

    node = rclpy.create_node("graph_watch", context=context)
    executor = SingleThreadedExecutor(context=node.context)
    executor.add_node(node)
    received = [] if estimates else [None]
    node.create_subscription(ObjectStateArray, "/estimator/objects",
                             lambda m: received.append(1), 10)
    planner = node.create_client(PlanPlacement, "/plan_placement")
    # The action server is seen in the graph (its goal service): no ActionClient needed.
    action_ready = lambda: any(name == "/pack_object/_action/send_goal"
                               for name, _ in node.get_service_names_and_types())
    deadline = time.monotonic() + timeout
    try:
        while not (planner.service_is_ready() and action_ready() and received):
            if time.monotonic() > deadline:
                missing = [what for what, ok in (
                    ("/plan_placement", planner.service_is_ready()),
                    ("/pack_object", action_ready()),
                    ("/estimator/objects", bool(received))) if not ok]
                raise TimeoutError(f"the graph did not come up within {timeout:.0f} s: "
                                   f"no {', '.join(missing)}")
            if cancelled():
                raise KeyboardInterrupt
            executor.spin_once(timeout_sec=0.05)
    finally:
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()


def main() -> int:
    parser = argparse.ArgumentParser(description="Start the PackItIn graph; Ctrl-C stops it.")
    parser.add_argument("--target", choices=TARGETS, default="sim",
                        help="the emulator (sim, the default) or a real Panda through the "
                             "franka bridge (robot); config/graph.yaml")
    parser.add_argument("--params", type=Path, help="YAML of {node: {parameter: value}}")
    parser.add_argument("--record", type=Path, help="record every topic into this bag folder")
    parser.add_argument("--logs", type=Path, default=Path("out/graph_logs"))
    args = parser.parse_args()
    overrides = {}
    if args.params:
        import yaml

        try:
            overrides = yaml.safe_load(args.params.read_text()) or {}
        except (OSError, yaml.YAMLError) as error:
            print(f"graph: cannot read {args.params}: {error}", file=sys.stderr)
            return 2
    nodes = graph_nodes(args.target)
    if uses_own_domain(args.target):
        domain = ros_isolation.isolate_this_process()
    else:  # the robot's graph: franka_ros2's domain, still never off this machine
        domain = ros_isolation.isolate_this_process(ros_isolation.join_graph_locally())
    env = ros_isolation.isolated_ros_env(domain_id=domain)
    import rclpy

    rclpy.init()
    from packitin_core.ros_util import quiet_interrupts

    quiet_interrupts()  # Ctrl-C under load: no traceback from a finaliser
    node = rclpy.create_node("graph_bringup")
    stop = []
    signal.signal(signal.SIGINT, lambda *_: stop.append(True))
    signal.signal(signal.SIGTERM, lambda *_: stop.append(True))
    try:
        with ros_isolation.NodeProcesses(env, args.logs) as processes:
            try:
                start_processes(processes, overrides, args.record, nodes=nodes)
                wait_until_up(node.context, cancelled=lambda: bool(stop))
            except (ValueError, TimeoutError) as error:
                print(f"graph: {error} (logs in {args.logs})", file=sys.stderr)
                return 1
            except KeyboardInterrupt:
                return 0
            print(f"graph up in ROS_DOMAIN_ID={domain} (LOCALHOST); logs in {args.logs}; "
                  f"Ctrl-C stops it")
            while not stop:
                time.sleep(0.2)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    os.environ.setdefault("MUJOCO_GL", "egl")
    raise SystemExit(main())
