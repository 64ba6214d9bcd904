"""Small ROS helpers every PackItIn node uses: parameters with descriptors, conversions."""

from __future__ import annotations

import threading
import time

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Pose
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.action import ActionClient
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

# Latched topics (/scene, /mpc/status, markers): late subscribers get the last message.
LATCHED = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL,
                     reliability=ReliabilityPolicy.RELIABLE)
# High-rate sensor streams: a best-effort subscriber matches reliable and best-effort
# publishers alike (drivers differ), and never stalls a publisher.
SENSOR = QoSProfile(depth=10, history=HistoryPolicy.KEEP_LAST,
                    reliability=ReliabilityPolicy.BEST_EFFORT)


def declare(node: Node, name: str, default, description: str, *, read_only: bool = False,
            low: float | None = None, high: float | None = None, choices: tuple = ()):
    """Declare a parameter with a descriptor (shown by `ros2 param describe`); returns its value.

    low/high become a range constraint for numbers; choices are listed in the constraint text
    and checked here, so a bad YAML value fails at start-up with a clear message.
    """
    descriptor = ParameterDescriptor(description=description, read_only=read_only)
    if choices:
        descriptor.additional_constraints = "one of: " + ", ".join(map(str, choices))
    if low is not None and high is not None:
        if isinstance(default, bool):
            pass
        elif isinstance(default, int):
            descriptor.integer_range = [IntegerRange(from_value=int(low), to_value=int(high))]
        elif isinstance(default, float):
            descriptor.floating_point_range = [FloatingPointRange(from_value=float(low),
                                                                  to_value=float(high))]
    value = node.declare_parameter(name, default, descriptor).value
    if choices and value not in choices:
        raise ValueError(f"parameter {name}={value!r} must be one of {list(choices)}")
    return value


def declare_pose_topics(node: Node, bodies_description: str) -> tuple[str, list[str]]:
    """The per-body PoseStamped inputs as natnet_ros2 and vrpn_mocap publish them:
    (`pose_topics.format`, `pose_topics.bodies`). The bodies are read-only and declared by type
    (an empty list default would be taken for a byte array): unset or [''] means none."""
    from rclpy.parameter import Parameter

    fmt = declare(node, "pose_topics.format", "/{body}/pose", "topic of a body's PoseStamped "
                  "({body} = its name); vrpn: /vrpn_mocap/{body}/pose")
    bodies = node.declare_parameter("pose_topics.bodies", Parameter.Type.STRING_ARRAY,
                                    ParameterDescriptor(read_only=True,
                                                        description=bodies_description))
    return fmt, [b for b in (bodies.value or []) if b]


def to_time(seconds: float) -> Time:
    nanoseconds = int(round(seconds * 1e9))
    return Time(sec=nanoseconds // 1_000_000_000, nanosec=nanoseconds % 1_000_000_000)


def from_time(stamp) -> float:
    return stamp.sec + stamp.nanosec * 1e-9


def set_stamp(stamp: Time, seconds: float) -> None:
    """Write seconds into an existing Time (cheaper than building one)."""
    nanoseconds = int(round(seconds * 1e9))  # round as to_time does: 1.325 s stays 1.325 s
    stamp.sec, stamp.nanosec = nanoseconds // 1_000_000_000, nanoseconds % 1_000_000_000


def set_xyz(vector, values) -> None:
    """Write three floats into a Vector3 / Point-like message in place."""
    vector.x, vector.y, vector.z = float(values[0]), float(values[1]), float(values[2])


def set_pose(pose: Pose, pos, quat) -> None:
    """Write a position and a MuJoCo quaternion (w, x, y, z) into an existing Pose."""
    set_xyz(pose.position, pos)
    o = pose.orientation
    o.w, o.x, o.y, o.z = float(quat[0]), float(quat[1]), float(quat[2]), float(quat[3])


def to_pose(pos, quat) -> Pose:
    """A Pose from a position and a MuJoCo quaternion (w, x, y, z)."""
    pose = Pose()
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in pos)
    pose.orientation.w, pose.orientation.x, pose.orientation.y, pose.orientation.z = (
        float(v) for v in quat)
    return pose


def from_pose(pose: Pose) -> tuple[np.ndarray, np.ndarray]:
    """(pos, quat w, x, y, z) of a Pose."""
    p, o = pose.position, pose.orientation
    return np.array([p.x, p.y, p.z]), np.array([o.w, o.x, o.y, o.z])


def call_service(client, request, timeout: float = 30.0, spin=None):
    """Wait for the service, call it and wait for the answer; TimeoutError after timeout s.

    spin: how to let the client's node run meanwhile (default: sleep, for a node that an
    executor spins in another thread)."""
    import time

    spin = spin or (lambda: time.sleep(0.02))
    deadline = time.monotonic() + timeout
    while not client.service_is_ready():
        if time.monotonic() > deadline:
            raise TimeoutError(f"service {client.srv_name} did not appear within {timeout:.0f} s")
        spin()
    future = client.call_async(request)
    while not future.done():
        if time.monotonic() > deadline:
            client.remove_pending_request(future)
            raise TimeoutError(f"no answer from {client.srv_name} within {timeout:.0f} s")
        spin()
    return future.result()


_malloc_trim = None


def release_freed_memory() -> None:
    """Return the free pages of the C heap to the OS (glibc's malloc_trim; no-op elsewhere).
    Call it after dropping a scene's models.

    A scene swap frees whole MuJoCo models and their MjData (15 MB arenas in the MPC). glibc
    serves such blocks from its heaps once its dynamic mmap threshold has risen, and keeps
    their touched pages resident after free(): the MPC node's RSS grew trial after trial (+11 %
    over 30 scene changes) while the bytes in use stayed flat. Trimmed after each swap it stays
    within 2 %. Costs 0.3-1.7 ms.
    """
    global _malloc_trim
    if _malloc_trim is None:
        try:
            import ctypes

            _malloc_trim = ctypes.CDLL("libc.so.6").malloc_trim
            _malloc_trim.argtypes = [ctypes.c_size_t]
        except (OSError, AttributeError):  # not glibc
            _malloc_trim = False
    if _malloc_trim:
        _malloc_trim(0)


def spin_until_shutdown(executor) -> None:
    """executor.spin() until Ctrl-C or the shutdown of its context.

    Ctrl-C shuts the context down under a running spin: a wait set built on it, or a take whose
    message conversion meets the KeyboardInterrupt, then raises RuntimeError (rclpy's RCLError
    is one) instead of the interrupt. That is a shutdown; with the context still up (the
    signal handler shuts it down from its own thread, possibly just after) it is a fault.
    """
    from rclpy.executors import ExternalShutdownException

    try:
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RuntimeError:
        deadline = time.monotonic() + 0.5
        while executor.context.ok():
            if time.monotonic() > deadline:
                raise
            time.sleep(0.01)


def quiet_interrupts() -> None:
    """Ctrl-C's KeyboardInterrupt can land in a finaliser (rclpy's Future.__del__ under a flood
    of messages), where Python prints it as an ignored exception with a traceback: the
    interrupt is the shutdown the user asked for, so say nothing of it there."""
    import sys

    previous = sys.unraisablehook
    if getattr(previous, "quiet_interrupts", False):
        return

    def hook(unraisable) -> None:
        if not isinstance(unraisable.exc_value, KeyboardInterrupt):
            previous(unraisable)

    hook.quiet_interrupts = True
    sys.unraisablehook = hook


def run_node(make_node, label: str, executor_threads: int = 1, args=None) -> None:
    """The main() of every PackItIn node: init, spin until Ctrl-C or shutdown, clean up.

    A bad parameter (type, range, choice) or an unreadable file raised while the node is built
    ends the process with one readable line and exit code 2, never a traceback.
    """
    import rclpy
    from rclpy.exceptions import ParameterException
    from rclpy.executors import (
        ExternalShutdownException,
        MultiThreadedExecutor,
        SingleThreadedExecutor,
    )

    rclpy.init(args=args)
    quiet_interrupts()
    node = None
    try:
        node = make_node()
        executor = (MultiThreadedExecutor(num_threads=executor_threads) if executor_threads > 1
                    else SingleThreadedExecutor())
        executor.add_node(node)
        spin_until_shutdown(executor)
    except (KeyboardInterrupt, ExternalShutdownException):  # Ctrl-C while the node was built
        pass
    except (ValueError, OSError, ParameterException) as error:
        print(f"packitin {label}: {error}")
        raise SystemExit(2) from None
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


class ThreadSafeActionClient(ActionClient):
    """An ActionClient whose requests may be sent from a thread other than the executor's.

    rclpy's client registers a request's sequence number only after sending it; an executor
    thread that takes the answer in between drops it ("Ignoring unexpected goal response")
    and the future never completes (ros2/rclpy#1123, fixed upstream after the Jazzy wheels
    this project pins). Sending and taking answers here hold one lock.
    """

    def __init__(self, *args, **kwargs):
        self._requests_lock = threading.RLock()
        super().__init__(*args, **kwargs)

    def take_data(self):
        with self._requests_lock:
            return super().take_data()

    def send_goal_async(self, *args, **kwargs):
        with self._requests_lock:
            return super().send_goal_async(*args, **kwargs)

    def _cancel_goal_async(self, *args, **kwargs):
        with self._requests_lock:
            return super()._cancel_goal_async(*args, **kwargs)

    def _get_result_async(self, *args, **kwargs):
        with self._requests_lock:
            return super()._get_result_async(*args, **kwargs)


class LatchedSubscription:
    """A transient-local subscription made again every `retry_period` s (steady clock) until
    its first message arrives.

    A latched sample reaches a late joiner when its reader matches the publisher's writer; once
    in a loaded test run a restarted estimator's reader never got the hardware's /scene and the
    node waited for minutes. A fresh reader is a fresh match. After the first message this is
    a plain subscription (live messages to a matched reader are delivered reliably).
    """

    def __init__(self, node: Node, msg_type, topic: str, callback, *,
                 retry_period: float = 5.0, callback_group=None):
        self._node, self._type, self._topic = node, msg_type, topic
        self._callback, self._group = callback, callback_group
        self.retry_period = float(retry_period)
        self.received = False
        self.resubscriptions = 0  # readers made again because nothing had arrived
        # A node already being spun can deliver the latched sample before the timer exists.
        self._timer = None
        self.subscription = self._subscribe()
        self._timer = node.create_timer(self.retry_period, self._retry,
                                        callback_group=callback_group,
                                        clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _subscribe(self):
        return self._node.create_subscription(self._type, self._topic, self._on_message,
                                              LATCHED, callback_group=self._group)

    def _on_message(self, msg) -> None:
        if not self.received:
            self.received = True
            if self._timer is not None:  # else _retry cancels it on its first call
                self._timer.cancel()
        self._callback(msg)

    def _retry(self) -> None:
        if self.received:
            self._timer.cancel()
            return
        self.resubscriptions += 1
        # Said once, then every minute or so: a node may legitimately wait long for its source.
        if self.resubscriptions == 1 or \
                self.resubscriptions % max(1, round(60.0 / self.retry_period)) == 0:
            self._node.get_logger().warn(
                f"nothing on {self._topic} after {self.resubscriptions * self.retry_period:g} s:"
                f" subscribing again (a missed latched sample is replayed to a new reader)")
        old, self.subscription = self.subscription, self._subscribe()
        self._node.destroy_subscription(old)


# Polled streams: the newest sample only, best effort (a lost one is superseded anyway).
NEWEST = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST,
                    reliability=ReliabilityPolicy.BEST_EFFORT)


class PolledStream:
    """A depth-1 subscription of a node nobody spins, read by take(): the newest sample of a
    high-rate stream without an executor waking for every message (in a Python process that
    executes callbacks, each costs more than the message's own work)."""

    def __init__(self, node: Node, msg_type, topic: str):
        self.node, self.msg_type, self.topic = node, msg_type, topic
        self.subscription = self._subscribe()
        self.last_sample: float | None = None  # s (monotonic) of the last sample taken

    def _subscribe(self):
        return self.node.create_subscription(self.msg_type, self.topic, lambda msg: None, NEWEST)

    def take(self):
        """The newest unread sample: (msg, when it was received, s on time.time()) or None."""
        with self.subscription.handle:
            taken = self.subscription.handle.take_message(self.msg_type, False)
        if taken is None:
            return None
        self.last_sample = time.monotonic()
        msg, info = taken
        received = (info or {}).get("received_timestamp") or 0
        return msg, received * 1e-9 if received > 0 else time.time()

    def silent_for(self) -> float:
        """s since the last sample (0 before the first: a stream not yet there is not lost)."""
        return 0.0 if self.last_sample is None else time.monotonic() - self.last_sample

    def resubscribe(self) -> None:
        self.node.destroy_subscription(self.subscription)
        self.subscription = self._subscribe()
        self.last_sample = time.monotonic()  # the next try after another quiet period
