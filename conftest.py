"""Test harness shared by every test of the repository.

Importing this module isolates the test run's ROS traffic before any test imports rclpy:
localhost-only discovery and a random ROS_DOMAIN_ID (tests that start processes get their own).

Fixtures:
- ros_context: a private, initialised rclpy.Context, shut down after the test.
- in_process_graph: nodes in a private context, spun by their own executor in a thread.
- process_graph: node processes in their own ROS domain, always killed at the end, plus an
  in-process graph in the same domain for the test's own clients and subscribers.
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent
sys.path.insert(0, str(REPO / "bringup_scripts"))  # ros_isolation, graph, trial, recorder, ...
sys.path.insert(0, str(REPO / "benchmarks"))  # soak, run_benchmark, ...

import ros_isolation  # noqa: E402

ros_isolation.isolate_this_process()

import rclpy  # noqa: E402
from rclpy._rclpy_pybind11 import RCLError  # noqa: E402
from rclpy.executors import MultiThreadedExecutor  # noqa: E402

from packitin_core.ros_util import call_service  # noqa: E402


class InProcessGraph:
    """Nodes sharing one private context, spun by a MultiThreadedExecutor in a thread."""

    def __init__(self, context: rclpy.Context):
        self.context = context
        self.executor = MultiThreadedExecutor(num_threads=4, context=context)
        self._nodes = []
        self.spin_error: Exception | None = None
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        try:
            self.executor.spin()
        except (rclpy.executors.ExternalShutdownException, rclpy.executors.ShutdownException):
            pass
        except RCLError as error:  # the context was shut down between two waits: normal
            if self.context.ok():
                self.spin_error = error
                raise
        except Exception as error:
            self.spin_error = error  # reported by wait_for: a dead executor delivers nothing
            raise

    def add(self, node):
        self._nodes.append(node)
        self.executor.add_node(node)
        return node

    def create_node(self, name: str, **kwargs):
        return self.add(rclpy.create_node(name, context=self.context, **kwargs))

    def wait_for(self, predicate: Callable[[], bool], timeout: float, what: str) -> None:
        """Poll predicate until it holds; fail the test with `what` after timeout seconds."""
        deadline = time.monotonic() + timeout
        while not predicate():
            if self.spin_error is not None:
                pytest.fail(f"the executor thread died: {self.spin_error!r}")
            if time.monotonic() > deadline:
                pytest.fail(f"timed out after {timeout:.1f} s waiting for {what}")
            time.sleep(0.02)

    def _sleep_while_spinning(self) -> None:
        if self.spin_error is not None:
            pytest.fail(f"the executor thread died: {self.spin_error!r}")
        time.sleep(0.02)

    def call(self, client, request, timeout: float = 10.0):
        """Call a service from the test thread; the executor thread delivers the response."""
        try:
            return call_service(client, request, timeout, spin=self._sleep_while_spinning)
        except TimeoutError as error:
            pytest.fail(str(error))

    def close(self) -> None:
        # Stop spinning first (shutting the context down ends spin()), so that no callback
        # runs while the nodes and the executor are destroyed.
        self.context.try_shutdown()
        self._thread.join(timeout=5.0)
        for node in self._nodes:
            node.destroy_node()
        self.executor.shutdown(timeout_sec=5.0)


def _init_context(domain_id: int | None = None) -> rclpy.Context:
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain_id)
    return context


@pytest.fixture
def ros_context():
    context = _init_context()
    yield context
    context.try_shutdown()


@pytest.fixture
def in_process_graph():
    graph = InProcessGraph(_init_context())
    yield graph
    graph.close()


class ProcessGraph:
    """Node processes in a ROS domain of their own, and the test's in-process side of it."""

    def __init__(self, log_dir: Path, own_participant_ids: bool = False):
        self.domain_id = ros_isolation.random_domain_id()
        self.env = ros_isolation.isolated_ros_env(domain_id=self.domain_id)
        self.processes = ros_isolation.NodeProcesses(self.env, log_dir, own_participant_ids)
        self.local = InProcessGraph(_init_context(self.domain_id))

    def start(self, name: str, argv: list[str]):
        return self.processes.start(name, argv)

    def start_python(self, name: str, script: Path | str, *args: str):
        return self.start(name, [sys.executable, str(script), *args])

    def close(self) -> str:
        """Stop everything; returns the processes' logs."""
        self.local.close()
        self.processes.stop_all()
        return self.processes.all_logs()


@pytest.fixture
def process_graph(tmp_path):
    graph = ProcessGraph(tmp_path / "logs")
    try:
        yield graph
    finally:
        logs = graph.close()
        if logs.strip():
            print(logs)  # shown by pytest only when the test failed
