"""Recording a live graph into a rosbag2 MCAP bag (bringup_scripts/recorder.py) and replaying it
(bringup_scripts/replay.py): clean stop, SIGKILL recovery, latched topics, custom_data."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rclpy.qos import QoSProfile
from rosbags.rosbag2 import Reader
from ruamel.yaml import YAML
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from packitin_core.ros_util import LATCHED
from packitin_msgs.msg import SceneDescription

SCRIPTS = Path(__file__).resolve().parent.parent / "bringup_scripts"
RECORDER = SCRIPTS / "recorder.py"
REPLAY = SCRIPTS / "replay.py"
sys.path.insert(0, str(SCRIPTS))

import recorder  # noqa: E402
import replay  # noqa: E402

TOPICS = ("/chatter", "/joint_states", "/scene")


def _start_talkers(graph):
    """/chatter (String, 20 Hz), /joint_states (JointState, 50 Hz), /scene latched, once."""
    node = graph.create_node("talkers")
    scene_pub = node.create_publisher(SceneDescription, "/scene", LATCHED)
    scene = SceneDescription(scene_id="scene_under_test", seed=7, h_max=0.25)
    scene.container_size = [0.3, 0.4, 0.2]
    scene_pub.publish(scene)  # before the recorder exists: it must get it as a late joiner
    chatter = node.create_publisher(String, "/chatter", 10)
    joints = node.create_publisher(JointState, "/joint_states", 10)
    sent = Counter()

    def say():
        chatter.publish(String(data=f"hello {sent['/chatter']}"))
        sent["/chatter"] += 1

    def move():
        msg = JointState(name=[f"fr3_joint{i}" for i in range(1, 8)],
                         position=[0.1 * i for i in range(7)], velocity=[0.0] * 7)
        msg.header.stamp = node.get_clock().now().to_msg()
        joints.publish(msg)
        sent["/joint_states"] += 1

    def quietly(callback):  # a last tick may race the graph's shutdown at the test's end
        def tick():
            if graph.context.ok():
                try:
                    callback()
                except Exception:
                    if graph.context.ok():
                        raise
        return tick

    node.create_timer(0.05, quietly(say))
    node.create_timer(0.02, quietly(move))
    return node, sent


def _record(process_graph, bag: Path, seconds: float, *extra: str):
    """Start the recorder process and wait until it subscribed to every talker topic."""
    talkers, _ = _start_talkers(process_graph.local)
    proc = process_graph.start_python(
        "recorder", RECORDER, "--out", str(bag), "--custom", "scene=scene_under_test",
        "seed=7", "method=test", *extra)
    process_graph.local.wait_for(
        lambda: all(talkers.count_subscribers(t) >= 1 for t in TOPICS), 30.0,
        "the recorder to subscribe to every topic")
    time.sleep(seconds)
    assert proc.poll() is None, process_graph.processes.log_text("recorder")
    return proc


def _metadata(bag: Path) -> dict:
    return YAML(typ="safe").load((bag / "metadata.yaml").read_text())[
        "rosbag2_bagfile_information"]


def _assert_bag_reads_back(bag: Path, expect_custom: bool = True) -> Counter:
    info = _metadata(bag)
    meta_counts = {t["topic_metadata"]["name"]: t["message_count"]
                   for t in info["topics_with_message_count"]}
    assert info["version"] == 9 and info["storage_identifier"] == "mcap"
    assert info["message_count"] == sum(meta_counts.values())
    if expect_custom:
        custom = info["custom_data"]
        assert custom["scene"] == "scene_under_test" and custom["seed"] == "7"
        assert custom["method"] == "test" and custom["run_id"] and custom["code_version"]

    # rosbags, with the project's types registered from the installed .msg files
    typestore = recorder.make_typestore()
    rosbags_counts = Counter()
    with Reader(bag) as reader:
        assert reader.message_count == info["message_count"]
        for connection, _, data in reader.messages():
            msg = typestore.deserialize_cdr(data, connection.msgtype)
            rosbags_counts[connection.topic] += 1
            if connection.topic == "/scene":
                assert msg.scene_id == "scene_under_test" and msg.seed == 7
            if connection.topic == "/joint_states":
                assert list(msg.name) == [f"fr3_joint{i}" for i in range(1, 8)]
        latched = [c for c in reader.connections if c.topic == "/scene"]
        assert latched and recorder.is_latched(latched[0].ext.offered_qos_profiles)
    assert dict(rosbags_counts) == meta_counts

    # mcap's own reader, decoding with the schemas stored in the file
    mcap_counts = Counter()
    chatter = []
    with open(next(bag.glob("*.mcap")), "rb") as f:
        for _, channel, _, decoded in make_reader(
                f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            mcap_counts[channel.topic] += 1
            if channel.topic == "/chatter":
                chatter.append(int(decoded.data.split()[1]))
    assert dict(mcap_counts) == meta_counts
    assert chatter == list(range(chatter[0], chatter[0] + len(chatter))), "lost or reordered"
    return mcap_counts


def test_recorder_stopped_with_sigint_writes_a_complete_bag(process_graph, tmp_path):
    bag = tmp_path / "run_bag"
    _record(process_graph, bag, 2.0)
    returncode = process_graph.processes.stop("recorder", signal.SIGINT, timeout=15.0)
    assert returncode == 0, process_graph.processes.log_text("recorder")
    assert recorder.bag_is_complete(bag)
    counts = _assert_bag_reads_back(bag)
    assert counts["/scene"] == 1
    assert counts["/chatter"] >= 20 and counts["/joint_states"] >= 50
    assert "/rosout" not in counts and "/parameter_events" not in counts

    info = replay.summary(bag)  # the offline summary, no ROS
    assert info["topics"]["/scene"]["latched"] and info["topics"]["/chatter"]["count"] > 0
    assert info["custom_data"]["scene"] == "scene_under_test" and info["duration_s"] > 1.0


# A SIGINT that comes while rosbags writes a message, after the bytes and before its count:
# the moment a Ctrl-C once hit in CI (the bag then held one message more than its
# metadata.yaml said). INIT is how the recorder's main() sets rclpy up. The script starts
# with Python's own SIGINT handler, as in a foreground process (started in the background by
# a shell, as CI may be, Python would inherit SIGINT ignored and the control case would see
# nothing).
SIGINT_MID_WRITE = """
import os, signal, sys
signal.signal(signal.SIGINT, signal.default_int_handler)
sys.path.insert(0, {scripts!r})
import rclpy
import recorder
{init}
bag = recorder.BagRecorder({bag!r})
bag.add_topic("/chatter", "std_msgs/msg/String")
storage = bag.writer.storage
write = storage.write
def write_then_interrupt(*args):
    write(*args)
    os.kill(os.getpid(), signal.SIGINT)  # Python runs the handler before write returns
storage.write = write_then_interrupt
try:
    bag.write("/chatter", 1, bytes(12))
finally:
    storage.write = write
    print("rclpy", "up" if rclpy.ok() else "shut down", flush=True)
    bag.close()
"""


def _write_interrupted_by_sigint(tmp_path, init: str):
    """Run SIGINT_MID_WRITE with rclpy set up by `init`: (the finished process, the bag)."""
    import ros_isolation

    bag = tmp_path / "bag"
    script = SIGINT_MID_WRITE.format(scripts=str(SCRIPTS), init=init, bag=str(bag))
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                            timeout=60, env=ros_isolation.isolated_ros_env())
    return result, bag


def test_a_sigint_in_the_middle_of_a_write_leaves_the_bag_complete(tmp_path):
    """The recorder's SIGINT shuts rclpy down instead of raising where the main thread is."""
    result, bag = _write_interrupted_by_sigint(tmp_path,
                                               "recorder.init_rclpy_stopping_on_signals()")
    assert result.returncode == 0, result.stdout + result.stderr
    assert "rclpy shut down" in result.stdout
    assert recorder.bag_is_complete(bag)
    with Reader(bag) as reader:
        assert reader.message_count == 1


def test_with_rclpys_default_handler_the_same_sigint_tears_the_bags_counts(tmp_path):
    """The control case: rclpy's default handler raises mid-write, as it once did in CI."""
    result, bag = _write_interrupted_by_sigint(tmp_path, "rclpy.init()")
    assert "KeyboardInterrupt" in result.stderr, result.stdout + result.stderr
    assert not recorder.bag_is_complete(bag)


def test_recorder_killed_leaves_a_readable_bag(process_graph, tmp_path):
    bag = tmp_path / "killed_bag"
    _record(process_graph, bag, 2.0, "--flush-period", "0.3")
    process_graph.processes.stop("recorder", signal.SIGKILL)
    # The recorder checkpoints the bag every flush period: what a kill leaves is the complete
    # bag of the last checkpoint. (A kill during a checkpoint, a few ms of every 0.3 s, leaves a
    # torn summary instead; replay.open_bag recovers that, see the test below.)
    if not recorder.bag_is_complete(bag):
        pytest.skip("the kill hit a checkpoint (rare); covered by the torn-bag test")
    counts = _assert_bag_reads_back(bag)
    assert counts["/scene"] == 1 and counts["/chatter"] >= 10 and counts["/joint_states"] >= 25
    assert replay.open_bag(bag) == bag
    schemas, channels, messages = recorder.scan_mcap(next(bag.glob("*.mcap")))
    assert len(messages) == sum(counts.values())


def test_torn_bag_is_recovered_up_to_its_last_complete_chunk(process_graph, tmp_path):
    bag = tmp_path / "torn_bag"
    _record(process_graph, bag, 1.5, "--flush-period", "0.3")
    # A clean stop, then a deterministic tear: cut through the last chunk, as a kill in the
    # middle of a checkpoint would leave the file.
    process_graph.processes.stop("recorder", signal.SIGINT)
    mcap_file = next(bag.glob("*.mcap"))
    with open(mcap_file, "rb") as f:
        summary = make_reader(f).get_summary()
    last = max(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    total = summary.statistics.message_count
    data = mcap_file.read_bytes()
    mcap_file.write_bytes(data[: last.chunk_start_offset + last.chunk_length // 2])
    assert not recorder.bag_is_complete(bag)
    schemas, channels, messages = recorder.scan_mcap(mcap_file)
    assert {c.topic for c in channels.values()} == set(TOPICS)
    assert 25 <= len(messages) < total, "everything but the torn last chunk"

    recovered = replay.open_bag(bag)  # replay's reader path recovers automatically
    assert recovered != bag and recorder.bag_is_complete(recovered)
    counts = _assert_bag_reads_back(recovered)
    assert sum(counts.values()) == len(messages) and counts["/scene"] == 1
    assert replay.summary(bag)["custom_data"]["recovered_from"] == str(bag)


def _write_test_bag(path: Path) -> list[str]:
    """A bag written ROS-free: a latched /scene at t0, then 10 /chatter messages over 1-2 s."""
    from rclpy.serialization import serialize_message

    bag = recorder.BagRecorder(path, custom_data={"scene": "replayed"})
    latched = recorder.qos_to_rosbags(LATCHED)
    bag.add_topic("/scene", "packitin_msgs/msg/SceneDescription", [latched])
    bag.add_topic("/chatter", "std_msgs/msg/String",
                  [recorder.qos_to_rosbags(QoSProfile(depth=10))])
    t0 = 1_700_000_000_000_000_000
    bag.write("/scene", t0, serialize_message(SceneDescription(scene_id="replayed", seed=3)))
    texts = [f"replayed {i}" for i in range(10)]
    for i, text in enumerate(texts):
        bag.write("/chatter", t0 + 1_000_000_000 + i * 100_000_000,
                  serialize_message(String(data=text)))
    bag.close()
    return texts


def test_replay_republishes_with_latched_topics_transient_local(process_graph, tmp_path):
    from rosgraph_msgs.msg import Clock

    bag = tmp_path / "replay_bag"
    texts = _write_test_bag(bag)
    graph = process_graph.local
    node = graph.create_node("listener")
    received, clocks, scenes = [], [], []
    node.create_subscription(String, "/chatter", lambda m: received.append(m.data), 10)
    node.create_subscription(Clock, "/clock", lambda m: clocks.append(m.clock.sec), 10)
    start = time.monotonic()
    # --delay 5: a busy host took more than the default 0.5 s to match the listener (every
    # /chatter message was published before it had).
    proc = process_graph.start_python("replay", REPLAY, str(bag), "--clock", "--hold", "20",
                                      "--delay", "5")
    graph.wait_for(lambda: node.count_publishers("/scene") >= 1, 30.0, "replay's publishers")
    # Subscribe to the latched topic only now, after the replay started: transient_local
    # durability must still deliver the scene published at the bag's first instant.
    graph.wait_for(lambda: len(received) >= 1, 30.0, "the first replayed /chatter message")
    node.create_subscription(SceneDescription, "/scene",
                             lambda m: scenes.append(m.scene_id), LATCHED)
    graph.wait_for(lambda: len(received) == len(texts), 30.0, "every /chatter message")
    graph.wait_for(lambda: scenes == ["replayed"], 10.0, "the latched /scene")
    assert received == texts
    assert time.monotonic() - start >= 1.0, "original timing (1 s before the first chatter)"
    assert clocks and set(clocks) <= {1_700_000_000, 1_700_000_001, 1_700_000_002}
    assert proc.poll() is None


@pytest.mark.parametrize("delay", ["-1", "nan"])
def test_replay_refuses_a_bad_delay_with_one_line(tmp_path, delay):
    done = subprocess.run([sys.executable, str(REPLAY), str(tmp_path / "bag"), "--delay", delay],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode != 0
    assert done.stderr.strip().count("\n") == 0 and "--delay" in done.stderr, done.stderr


@pytest.mark.parametrize("rate", [0.0, -1.0])
def test_replay_rejects_non_positive_rates(tmp_path, rate):
    with pytest.raises(ValueError):
        replay.Player(None, tmp_path / "missing", rate=rate)


def test_every_checkpoint_is_a_complete_bag(tmp_path):
    """ROS-free: after each flush the file on disk reads back whole, counts matching."""
    from rclpy.serialization import serialize_message

    bag = recorder.BagRecorder(tmp_path / "checkpoints", custom_data={"seed": "1"})
    assert recorder.bag_is_complete(bag.path)  # checkpointed (empty) from the start
    bag.add_topic("/chatter", "std_msgs/msg/String")
    for round_ in range(3):
        for i in range(4):
            bag.write("/chatter", 10 * round_ + i, serialize_message(String(data=f"{round_}.{i}")))
        bag.flush()
        assert recorder.bag_is_complete(bag.path)
        with Reader(bag.path) as reader:
            assert reader.message_count == 4 * (round_ + 1)
            assert len(list(reader.messages())) == 4 * (round_ + 1)
        with open(next(bag.path.glob("*.mcap")), "rb") as f:
            assert make_reader(f).get_summary().statistics.message_count == 4 * (round_ + 1)
    bag.write("/chatter", 100, serialize_message(String(data="last")))
    bag.close()
    info = replay.summary(bag.path)
    assert info["message_count"] == 13 and info["custom_data"]["seed"] == "1"
    _, messages = replay.read_messages(bag.path)
    assert [t for _, t, _ in messages] == [0, 1, 2, 3, 10, 11, 12, 13, 20, 21, 22, 23, 100]


def _read_back_everything(bag: Path) -> list[int]:
    """Sequence numbers of a complete bag read with rosbags and with mcap's ROS 2 decoder,
    which must agree with each other and with metadata.yaml."""
    info = _metadata(bag)
    typestore = recorder.make_typestore()
    with Reader(bag) as reader:
        assert reader.message_count == info["message_count"]
        seen = [int(typestore.deserialize_cdr(data, c.msgtype).data.split()[0])
                for c, _, data in reader.messages()]
    with open(next(bag.glob("*.mcap")), "rb") as f:
        decoded = [int(m.data.split()[0]) for _, _, _, m in make_reader(
            f, decoder_factories=[DecoderFactory()]).iter_decoded_messages()]
    assert decoded == seen and len(seen) == info["message_count"]
    return seen


def test_chunks_closed_between_checkpoints_stay_in_the_bag(tmp_path):
    """ROS-free: more than a chunk (1 MiB) between two checkpoints. rosbags closes such a chunk
    by itself; it used to land behind the last checkpoint's footer, be cut off by the next
    checkpoint and stay indexed: a bag that bag_is_complete() accepted but that read back
    truncated (or with a chunk checksum mismatch)."""
    from rclpy.serialization import serialize_message

    bag = recorder.BagRecorder(tmp_path / "big")
    bag.add_topic("/chatter", "std_msgs/msg/String")
    n = 0
    for _ in range(3):
        for _ in range(1500):  # about 1.5 MB
            bag.write("/chatter", 1000 + n, serialize_message(String(data=f"{n} " + "x" * 1000)))
            n += 1
        bag.flush()
        assert recorder.bag_is_complete(bag.path)
        assert _read_back_everything(bag.path) == list(range(n))
    for _ in range(1500):  # and the same without a checkpoint before the close
        bag.write("/chatter", 1000 + n, serialize_message(String(data=f"{n} " + "x" * 1000)))
        n += 1
    bag.close()
    assert recorder.bag_is_complete(bag.path)
    assert _read_back_everything(bag.path) == list(range(n))
    recovered = recorder.recover_bag(bag.path)  # recovery writes many chunks in one go
    assert recorder.bag_is_complete(recovered)
    assert _read_back_everything(recovered) == list(range(n))


_WRITE_UNTIL_KILLED = """
import sys, time
sys.path.insert(0, sys.argv[2])
import recorder
from rclpy.serialization import serialize_message
from std_msgs.msg import String
bag = recorder.BagRecorder(sys.argv[1])
bag.add_topic("/small", "std_msgs/msg/String")
bag.add_topic("/big", "std_msgs/msg/String")
print("ready", flush=True)
n, last = 0, time.monotonic()
while True:
    # Every 20th message 0.1 to 1.5 MB: chunks also close by themselves between checkpoints.
    big = n % 20 == 19
    text = f"{n} " + ("y" * (100_000 * (1 + n % 15)) if big else "x" * 200)
    bag.write("/big" if big else "/small", time.time_ns(), serialize_message(String(data=text)))
    n += 1
    time.sleep(0.001)
    if time.monotonic() - last > 0.05:
        bag.flush()
        last = time.monotonic()
"""


def test_a_bag_killed_at_any_moment_reads_back_up_to_its_last_complete_chunk(tmp_path):
    """ROS-free: a writer checkpointing every 50 ms is SIGKILLed at random moments. Whatever it
    leaves is either a complete bag or one that recover_bag() makes complete; both read back
    with rosbags and mcap, and hold an unbroken prefix of what was written."""
    import random
    import subprocess

    rng = random.Random(1234)
    outcomes = Counter()
    for i in range(12):
        bag = tmp_path / f"killed_{i}"
        proc = subprocess.Popen([sys.executable, "-c", _WRITE_UNTIL_KILLED, str(bag),
                                 str(SCRIPTS)], stdout=subprocess.PIPE, text=True)
        try:
            assert proc.stdout.readline().strip() == "ready"
            time.sleep(rng.uniform(0.1, 0.6))
        finally:
            proc.kill()
            proc.wait(10)
            proc.stdout.close()
        _, _, scanned = recorder.scan_mcap(next(bag.glob("*.mcap")))
        complete = recorder.bag_is_complete(bag)
        outcomes["complete" if complete else "recovered"] += 1
        seen = _read_back_everything(bag if complete else recorder.recover_bag(bag))
        assert len(seen) == len(scanned)
        assert seen == sorted(seen) and seen == list(range(len(seen))), "a gap in the bag"
    assert outcomes["complete"] + outcomes["recovered"] == 12
