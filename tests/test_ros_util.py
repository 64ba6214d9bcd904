"""packitin_core.ros_util on real DDS: LatchedSubscription makes its reader again while nothing
has arrived, and is a plain subscription once a message has; run_node ends cleanly on Ctrl-C."""

from __future__ import annotations

import time

from std_msgs.msg import String

from packitin_core.ros_util import LATCHED, LatchedSubscription

TOPIC = "/latched_subscription_test"


def test_a_latched_subscription_resubscribes_until_its_first_message(in_process_graph):
    graph = in_process_graph
    node = graph.create_node("latched_subscriber")
    received = []
    sub = LatchedSubscription(node, String, TOPIC, received.append, retry_period=0.3)
    graph.wait_for(lambda: sub.resubscriptions >= 2, 10.0, "two resubscriptions")
    assert not received and not sub.received

    publisher = graph.create_node("latched_publisher").create_publisher(String, TOPIC, LATCHED)
    publisher.publish(String(data="first"))  # before or after the reader matches: latched
    graph.wait_for(lambda: received, 20.0, "the latched message")
    assert [m.data for m in received] == ["first"]

    count = sub.resubscriptions
    time.sleep(1.0)  # three retry periods
    assert sub.resubscriptions == count, "it resubscribed after its first message"
    publisher.publish(String(data="second"))
    graph.wait_for(lambda: len(received) == 2, 10.0, "the live message")
    assert [m.data for m in received] == ["first", "second"]


def test_a_sample_latched_before_the_subscription_arrives_without_a_resubscription(
        in_process_graph):
    graph = in_process_graph
    publisher = graph.create_node("early_publisher").create_publisher(String, TOPIC, LATCHED)
    publisher.publish(String(data="already there"))
    received = []
    sub = LatchedSubscription(graph.create_node("late_subscriber"), String, TOPIC,
                              received.append, retry_period=30.0)
    graph.wait_for(lambda: received, 20.0, "the latched message")
    assert [m.data for m in received] == ["already there"] and sub.resubscriptions == 0


def test_a_sample_delivered_before_the_retry_timer_exists_is_taken(in_process_graph):
    """A node already being spun can get the latched sample between the subscription's
    creation and the retry timer's (once in a loaded CI run: the executor thread died)."""
    graph = in_process_graph
    publisher = graph.create_node("early_publisher").create_publisher(String, TOPIC, LATCHED)
    publisher.publish(String(data="already there"))
    node = graph.create_node("late_subscriber")
    received = []
    create_timer = node.create_timer

    def timer_after_the_sample(*args, **kwargs):
        deadline = time.monotonic() + 20.0
        while not received and graph.spin_error is None and time.monotonic() < deadline:
            time.sleep(0.01)
        return create_timer(*args, **kwargs)

    node.create_timer = timer_after_the_sample
    sub = LatchedSubscription(node, String, TOPIC, received.append, retry_period=0.2)
    graph.wait_for(lambda: received, 20.0, "the latched message")
    time.sleep(0.6)  # the retry timer's first calls cancel it
    assert graph.spin_error is None, graph.spin_error
    assert [m.data for m in received] == ["already there"] and sub.resubscriptions == 0


# A node built by run_node that takes a flood of joint states, and the flood's publisher.
_FLOODED_NODE = """
from rclpy.node import Node
from sensor_msgs.msg import JointState
from packitin_core.ros_util import run_node

class Flooded(Node):
    def __init__(self):
        super().__init__("flooded")
        self.create_subscription(JointState, "/flood", self._on_state, 100)
        self.taken = 0

    def _on_state(self, msg):
        self.taken += 1
        if self.taken == 1:
            print("taking", flush=True)

run_node(Flooded, "flooded")
print("exited", flush=True)
"""
_FLOOD = """
import time
import rclpy
from sensor_msgs.msg import JointState
rclpy.init()
node = rclpy.create_node("flood")
publisher = node.create_publisher(JointState, "/flood", 100)
msg = JointState(name=[f"j{i}" for i in range(7)], position=[0.1] * 7, velocity=[0.0] * 7)
try:
    while rclpy.ok():
        for _ in range(20):
            publisher.publish(msg)
        time.sleep(0.001)
except (KeyboardInterrupt, Exception):
    pass
"""


def test_ctrl_c_under_a_flood_of_messages_ends_a_node_cleanly():
    """Ctrl-C shuts rclpy's context down under a spinning executor; the wait set or a message
    conversion that meets it raises RuntimeError instead of KeyboardInterrupt (seen in 2 of 12
    interrupts before spin_until_shutdown took it for the shutdown it is). Each interrupt must
    end the node with exit code 0 and no traceback."""
    import signal
    import subprocess
    import sys

    from ros_isolation import isolated_ros_env

    env = isolated_ros_env()
    flood = subprocess.Popen([sys.executable, "-c", _FLOOD], env=env,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        for attempt in range(6):
            node = subprocess.Popen([sys.executable, "-c", _FLOODED_NODE], env=env,
                                    stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
            try:
                assert node.stdout.readline().strip() == "taking", "no message reached the node"
                time.sleep(0.2 * attempt)  # interrupt at different moments of the flood
                node.send_signal(signal.SIGINT)
                output, _ = node.communicate(timeout=30)
            finally:
                if node.poll() is None:
                    node.kill()
            assert node.returncode == 0, output[-2000:]
            assert "Traceback" not in output, output[-2000:]
            # (rclpy may warn at exit of a handler coroutine the interrupt left unawaited.)
            assert "exited" in output.splitlines(), output[-2000:]
    finally:
        flood.kill()
        flood.wait()


def test_an_interrupt_in_a_finaliser_is_not_printed_as_a_traceback():
    """Ctrl-C can land in rclpy's Future.__del__; run_node (and the scripts) keep quiet there,
    and other ignored exceptions still show."""
    import subprocess
    import sys

    script = """
import sys
from packitin_core.ros_util import quiet_interrupts
class Interrupted:
    def __del__(self):
        raise {error}
if sys.argv[1] == "quiet":
    quiet_interrupts()
Interrupted()
print("done", flush=True)
"""
    def run(error, mode):
        return subprocess.run([sys.executable, "-c", script.format(error=error), mode],
                              capture_output=True, text=True, timeout=60)

    loud = run("KeyboardInterrupt", "loud")
    assert "Exception ignored" in loud.stderr and "KeyboardInterrupt" in loud.stderr
    quiet = run("KeyboardInterrupt", "quiet")
    assert quiet.stdout.strip() == "done" and quiet.stderr == ""
    other = run("ValueError('a real fault')", "quiet")
    assert "a real fault" in other.stderr
