#!/usr/bin/env python3
"""Publish a recorded rosbag2 MCAP bag with its original timing (like `ros2 bag play`).

    replay.py BAG [--rate 1.0] [--clock] [--loop] [--hold SECONDS] [--offline]

- Messages are published as the raw CDR bytes of the bag (rclpy's Publisher.publish accepts
  bytes and publishes them serialized), at their recorded times scaled by 1/--rate.
- Topics whose every offered QoS profile is transient_local (latched: /scene, /tf_static) are
  re-published transient_local, so late subscribers still get them; reliability follows the
  offered profiles too.
- --clock publishes rosgraph_msgs/Clock from the bag's time (with every message and at least
  every 10 ms of wall time while waiting).
- A bag whose recorder was killed (no footer, provisional metadata.yaml, or no metadata.yaml)
  is first rewritten by recorder.recover_bag into <bag>_recovered (up to its last flushed chunk).
- --offline prints a summary (topics, counts, duration, custom_data) and, for a bag of a
  packing run, its outcome and the paper's metrics recomputed from the recorded messages
  (bag_analysis.run_metrics), without ROS; with --render DIR it also writes the run's
  before/after renders and MP4 there.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from recorder import (  # noqa: E402
    _message_class,
    bag_is_complete,
    is_latched,
    keep_last_qos,
    make_typestore,
    recover_bag,
)
from rosbags.interfaces import QosReliability  # noqa: E402
from rosbags.rosbag2 import Reader  # noqa: E402


def open_bag(bag: Path | str) -> Path:
    """The path of a readable bag: bag itself, or its recovered copy if it is incomplete."""
    bag = Path(bag)
    if bag_is_complete(bag):
        return bag
    recovered = bag.with_name(bag.name + "_recovered")
    if not bag_is_complete(recovered):
        print(f"{bag} is incomplete (recorder killed?): recovering into {recovered}",
              file=sys.stderr)
        recover_bag(bag, recovered)
    return recovered


def summary(bag: Path | str) -> dict:
    """Topics, counts, duration and custom_data of a bag (no ROS needed)."""
    path = open_bag(bag)
    with Reader(path) as reader:
        topics = {}
        for c in reader.connections:
            qos = list(c.ext.offered_qos_profiles)
            topics[c.topic] = {"type": c.msgtype, "count": c.msgcount, "latched": is_latched(qos)}
        return {
            "path": str(path),
            "message_count": reader.message_count,
            "duration_s": reader.duration / 1e9,
            "start_time_ns": reader.start_time if reader.message_count else None,
            "topics": topics,
            "custom_data": dict(reader.storage.metadata.custom or {}),
        }


def read_messages(bag: Path | str):
    """(connections, [(topic, timestamp_ns, raw bytes)]) of a bag, time-ordered."""
    path = open_bag(bag)
    with Reader(path) as reader:
        connections = list(reader.connections)
        messages = [(c.topic, t, bytes(d)) for c, t, d in reader.messages()]
    return connections, messages


def publisher_qos(offered):
    """The recorded publishers' QoS (rosbags profiles) as one rclpy profile to replay with."""
    reliable = not offered or all(q.reliability == QosReliability.RELIABLE for q in offered)
    return keep_last_qos(reliable, is_latched(offered), max([10] + [int(q.depth) for q in offered]))


class Player:
    """Publishes a bag's messages through raw publishers of an rclpy node."""

    def __init__(self, node, bag: Path | str, rate: float = 1.0, clock: bool = False):
        if rate <= 0:
            raise ValueError("rate must be positive")
        self.node = node
        self.rate = rate
        self.connections, self.messages = read_messages(bag)
        self.publishers = {}
        for c in self.connections:
            if c.topic in self.publishers:
                continue
            self.publishers[c.topic] = node.create_publisher(
                _message_class(c.msgtype), c.topic,
                publisher_qos(list(c.ext.offered_qos_profiles)))
        self.clock_pub = None
        if clock:
            from rclpy.qos import QoSProfile
            from rosgraph_msgs.msg import Clock
            self._clock_cls = Clock
            self.clock_pub = node.create_publisher(Clock, "/clock", QoSProfile(depth=10))
        self.published = 0

    def _publish_clock(self, bag_ns: int) -> None:
        if self.clock_pub is not None:
            msg = self._clock_cls()
            msg.clock.sec, msg.clock.nanosec = divmod(int(bag_ns), 1_000_000_000)
            self.clock_pub.publish(msg)

    def play_once(self, should_stop=lambda: False) -> int:
        """Publish every message at its (rate-scaled) time; returns the number published."""
        if not self.messages:
            return 0
        t0_bag = self.messages[0][1]
        t0_wall = time.monotonic()
        count = 0
        for topic, stamp, data in self.messages:
            due = t0_wall + (stamp - t0_bag) / 1e9 / self.rate
            while True:
                if should_stop():
                    return count
                now = time.monotonic()
                if now >= due:
                    break
                if self.clock_pub is not None:
                    self._publish_clock(t0_bag + (now - t0_wall) * self.rate * 1e9)
                time.sleep(min(0.01, due - now))
            self._publish_clock(stamp)
            self.publishers[topic].publish(data)
            count += 1
            self.published += 1
        return count


def print_summary(info: dict) -> None:
    print(f"bag: {info['path']}")
    print(f"messages: {info['message_count']}  duration: {info['duration_s']:.3f} s")
    print("custom_data:")
    for key, value in sorted(info["custom_data"].items()):
        print(f"  {key}: {value}")
    print("topics:")
    for topic, t in sorted(info["topics"].items()):
        latched = "  (latched)" if t["latched"] else ""
        print(f"  {topic}  [{t['type']}]  {t['count']}{latched}")


def _offline_analysis(bag: Path, render: Path | None) -> int:
    import json

    import bag_analysis

    try:
        timeline = bag_analysis.read_timeline(bag)
    except ValueError:
        if render:
            print(f"replay: {bag} holds no packing run to render", file=sys.stderr)
            return 1
        return 0  # a bag of something else: the summary is all there is
    print("run: " + json.dumps(bag_analysis.run_metrics(timeline)))
    if render:
        for label, path in bag_analysis.render_run(bag, render, progress=True).items():
            print(f"{label}: {path}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("bag")
    parser.add_argument("--rate", type=float, default=1.0)
    parser.add_argument("--clock", action="store_true", help="publish /clock from bag time")
    parser.add_argument("--loop", action="store_true")
    parser.add_argument("--offline", action="store_true",
                        help="print a summary and the run's metrics, no ROS")
    parser.add_argument("--render", type=Path, metavar="DIR",
                        help="with --offline: write the run's renders and MP4 into DIR")
    parser.add_argument("--hold", type=float, default=0.0,
                        help="seconds to keep publishing latched topics after playback")
    parser.add_argument("--delay", type=float, default=0.5,
                        help="seconds to wait before playing, for subscribers to match (as "
                             "ros2 bag play --delay); a busy host may need more")
    args = parser.parse_args(argv)
    if not (math.isfinite(args.delay) and args.delay >= 0):
        print(f"replay.py: --delay must be a finite number >= 0, got {args.delay}",
              file=sys.stderr)
        return 2

    if args.offline:
        print_summary(summary(args.bag))
        return _offline_analysis(args.bag, args.render)

    import threading

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import ros_isolation

    ros_isolation.join_graph_locally()  # DDS stays on this machine, in the graph's domain
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

    from packitin_core.ros_util import spin_until_shutdown

    make_typestore()  # fail early if the project's types cannot be loaded
    rclpy.init()
    from packitin_core.ros_util import quiet_interrupts

    quiet_interrupts()  # Ctrl-C under load: no traceback from a finaliser
    node = rclpy.create_node("packitin_replay")
    player = Player(node, args.bag, rate=args.rate, clock=args.clock)
    executor = SingleThreadedExecutor()
    executor.add_node(node)

    # Discovery and graph events while the main thread publishes, until the shutdown below.
    spinner = threading.Thread(target=spin_until_shutdown, args=(executor,), daemon=True)
    spinner.start()
    stop = lambda: not rclpy.ok()  # noqa: E731
    try:
        time.sleep(args.delay)  # let subscribers match before the first message goes out
        while True:
            player.play_once(stop)
            if not args.loop or stop():
                break
            time.sleep(0.01)  # a bag of one instant must not turn --loop into a busy loop
        print(f"published {player.published} messages", flush=True)
        # Keep the publishers (and the latched topics' transient_local history) up for late
        # joiners; Ctrl-C ends the wait early.
        deadline = time.monotonic() + args.hold
        while not stop() and time.monotonic() < deadline:
            time.sleep(0.05)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        # Stop spinning before destroying the node (destroying it under a spinning executor
        # aborts the process).
        rclpy.try_shutdown()
        spinner.join(timeout=5.0)
        executor.shutdown(timeout_sec=5.0)
        node.destroy_node()
    return 0


if __name__ == "__main__":
    sys.exit(main())
