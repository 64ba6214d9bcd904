#!/usr/bin/env python3
"""Record every topic of the ROS graph into a rosbag2 MCAP folder (like `ros2 bag record -a`).

    recorder.py --out BAG_DIR [--topics /a /b ...] [--custom KEY=VALUE ...] [--flush-period 0.5]

The ROS-free core (type registration, BagRecorder, recover_bag) is importable without rclpy.

Design:
- Raw CDR bytes of `raw=True` subscriptions are written as they came off the wire
  (rclpy.serialization.serialize_message can append padding that rosbags rejects).
- Each subscription matches its publishers' QoS (transient_local only if every publisher offers
  it, so latched topics such as /scene are received by a late-joining recorder; reliable only if
  every publisher is reliable), and the publishers' profiles are stored as offered_qos_profiles.
- Kill-safety: every --flush-period seconds (and once at start) the bag is checkpointed: the
  pending MCAP chunk is appended to the data section, then a summary, footer and metadata.yaml
  with the counts so far are written (Writer.close() on a file kept open); the next checkpoint
  truncates that summary and appends the next chunk in its place. The .mcap only ever grows by
  appending at the end of its data section, so whatever a kill leaves is either the complete
  bag of the last checkpoint (rosbags and mcap read it as-is) or that data section followed by
  a torn tail without a valid footer. Every chunk goes to the end of the data section, also
  the ones rosbags closes by itself when a chunk passes 1 MiB between two checkpoints (those
  were once appended after the checkpoint's footer and then cut off by the next checkpoint
  while the summary still indexed them: a bag that looked complete but read back truncated).
  bag_is_complete() accepts only a footer whose summary matches metadata.yaml and indexes
  chunks inside the data section; anything else is recovered by recover_bag() (used by
  replay.py), which reads the complete records with mcap's StreamReader and rewrites a closed
  bag <bag>_recovered. SIGINT/SIGTERM close the bag cleanly (last chunk, summary, footer,
  final metadata.yaml).
"""

from __future__ import annotations

import argparse
import importlib
import os
import shutil
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability
from rosbags.interfaces import QosTime as RbQosTime
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from ruamel.yaml import YAML

EXCLUDED_BY_DEFAULT = ("/rosout", "/parameter_events")
_REPO = Path(__file__).resolve().parent.parent


# ---------------------------------------------------------------- types (ROS-free)

def _share_dirs() -> list[Path]:
    prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    if sys.prefix not in prefixes:
        prefixes.append(sys.prefix)
    return [Path(p) / "share" for p in prefixes]


def package_msg_definitions(package: str) -> dict[str, str]:
    """{'pkg/msg/Type': .msg text} of an installed interface package (ament index share)."""
    for share in _share_dirs():
        msg_dir = share / package / "msg"
        if msg_dir.is_dir():
            return {f"{package}/msg/{p.stem}": p.read_text()
                    for p in sorted(msg_dir.glob("*.msg"))}
    return {}


def register_package(typestore, package: str) -> bool:
    """Register every .msg of an installed package with a rosbags typestore."""
    types = {}
    for name, text in package_msg_definitions(package).items():
        types.update(get_types_from_msg(text, name))
    if not types:
        return False
    typestore.register(types)
    return True


def make_typestore(packages=("packitin_msgs",)):
    """A ROS 2 Jazzy typestore with the project's own message types registered."""
    typestore = get_typestore(Stores.ROS2_JAZZY)
    for package in packages:
        register_package(typestore, package)
    return typestore


def ensure_type(typestore, msgtype: str) -> bool:
    """Make msgtype known to typestore, loading its package from the ament index if needed."""
    if msgtype in typestore.fielddefs:
        return True
    package = msgtype.split("/")[0]
    try:
        register_package(typestore, package)
    except Exception:  # a package whose .msg files rosbags cannot parse
        return False
    return msgtype in typestore.fielddefs


def register_from_schemas(typestore, schemas: dict[str, str]) -> None:
    """Register types from MCAP ros2msg schema texts (the .msg text plus its dependencies)."""
    for name, text in schemas.items():
        if name in typestore.fielddefs:
            continue
        try:
            typestore.register(get_types_from_msg(text, name))
        except Exception:
            pass


# ---------------------------------------------------------------- QoS conversion (ROS-free)

def qos_to_rosbags(profile) -> Qos:
    """An rclpy QoSProfile (or anything with the same attributes) as a rosbags Qos."""

    def t(duration) -> RbQosTime:
        ns = duration.nanoseconds if hasattr(duration, "nanoseconds") else int(duration)
        if ns >= 2**63 - 1 or ns < 0:  # "infinite" as rosbag2 writes it
            return RbQosTime(2147483647, 4294967295)
        return RbQosTime(ns // 1_000_000_000, ns % 1_000_000_000)

    return Qos(
        history=QosHistory(int(profile.history)),
        depth=int(profile.depth),
        reliability=QosReliability(int(profile.reliability)),
        durability=QosDurability(int(profile.durability)),
        deadline=t(profile.deadline),
        lifespan=t(profile.lifespan),
        liveliness=QosLiveliness(int(profile.liveliness)),
        liveliness_lease_duration=t(profile.liveliness_lease_duration),
        avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions),
    )


def is_latched(qos_profiles) -> bool:
    return bool(qos_profiles) and all(
        q.durability == QosDurability.TRANSIENT_LOCAL for q in qos_profiles)


# ---------------------------------------------------------------- bag writing (ROS-free)

def code_version() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=_REPO, capture_output=True,
                             text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return out.stdout.strip() if out.returncode == 0 and out.stdout.strip() else "unknown"


class _KeepOpen:
    """A file whose close() does nothing, so that Writer.close() can serve as a checkpoint."""

    def __init__(self, f):
        self._f = f

    def write(self, data):
        return self._f.write(data)

    def tell(self):
        return self._f.tell()

    def seek(self, *args):
        return self._f.seek(*args)

    def truncate(self, *args):
        return self._f.truncate(*args)

    def flush(self):
        return self._f.flush()

    def fileno(self):
        return self._f.fileno()

    def close(self):
        self._f.flush()

    def really_close(self):
        self._f.close()


class BagRecorder:
    """A rosbags MCAP Writer that is safe to use from several threads and flushes on demand."""

    def __init__(self, out: Path | str, custom_data: dict[str, str] | None = None,
                 typestore=None):
        self.path = Path(out)
        self.typestore = typestore if typestore is not None else make_typestore()
        self.writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
        self.custom_data = {"run_id": uuid.uuid4().hex, **(custom_data or {})}
        for key, value in self.custom_data.items():
            self.writer.set_custom_data(key, str(value))
        self.connections: dict[str, object] = {}
        self.lock = threading.Lock()
        self.closed = False
        self._data_end: int | None = None  # where the data section ends
        self._summary_written = False  # a summary + footer follow the data section
        self.writer.open()
        self._take_over_chunk_writing()
        self.flush()  # an empty but complete bag (custom_data included) from the start

    def _take_over_chunk_writing(self) -> None:
        """Make every chunk, whoever closes it, go to the end of the data section.

        rosbags' McapWriter.write() closes a chunk by itself once it passes 1 MiB, writing it
        at the file's current position: after a checkpoint that is behind the footer, where the
        next checkpoint would cut it off. Wrapped, close_chunk() first truncates the last
        checkpoint's summary (the file then has no footer until the next checkpoint: a kill in
        between leaves a torn bag that recover_bag() reads up to its last complete chunk).
        """
        storage = self.writer.storage
        storage.bio = _KeepOpen(storage.bio)
        close_chunk = storage.close_chunk

        def close_chunk_at_data_end() -> None:
            self._truncate_to_data_end()
            self._summary_written = False
            close_chunk()
            self._data_end = storage.bio.tell()

        storage.close_chunk = close_chunk_at_data_end

    def add_topic(self, topic: str, msgtype: str, offered_qos: list[Qos] = (),
                  msgdef: str | None = None, rihs01: str | None = None) -> bool:
        """Add a connection; False if the type's definition is unknown."""
        with self.lock:
            if topic in self.connections:
                return True
            if msgdef is None and not ensure_type(self.typestore, msgtype):
                return False
            kwargs = ({"msgdef": msgdef, "rihs01": rihs01} if msgdef is not None and rihs01
                      else {"typestore": self.typestore})
            self.connections[topic] = self.writer.add_connection(
                topic, msgtype, offered_qos_profiles=list(offered_qos), **kwargs)
            return True

    def write(self, topic: str, timestamp_ns: int, data: bytes) -> None:
        with self.lock:
            if not self.closed:
                self.writer.write(self.connections[topic], timestamp_ns, data)

    def flush(self, fsync: bool = False) -> None:
        """Checkpoint: make the file on disk a complete, readable bag of everything so far.

        The pending chunk is written at the end of the data section, followed by a summary,
        a footer and an updated metadata.yaml (Writer.close() run on a file that is not really
        closed). The next checkpoint (or a chunk rosbags closes by itself at 1 MiB) truncates
        that summary and appends the next chunk there. A SIGKILL at any time but during a
        checkpoint (or between such a chunk and the next checkpoint) leaves a bag that rosbags
        and mcap read as-is; otherwise the file is the data section and a torn tail, which
        bag_is_complete() rejects and recover_bag() reads up to its last complete chunk.
        """
        with self.lock:
            if self.closed:
                return
            storage = self.writer.storage
            bio = storage.bio
            if not storage.chunk.bio.tell() and self._summary_written:
                return  # nothing new since the last checkpoint
            self._truncate_to_data_end()
            if storage.chunk.bio.tell():
                storage.close_chunk()  # at the end of the data section; sets _data_end
            self._data_end = bio.tell()
            try:
                self.writer.close()  # summary + footer + metadata.yaml; _KeepOpen ignores close()
            finally:
                # A SIGINT (KeyboardInterrupt) inside close() must not leave the writer without
                # its storage: close() after it truncates back to the data end and finishes.
                self.writer.storage = storage
            bio.flush()
            if fsync:
                os.fsync(bio.fileno())
            self._summary_written = True

    def _truncate_to_data_end(self) -> None:
        """Drop whatever follows the data section (the last checkpoint's summary)."""
        bio = self.writer.storage.bio
        if self._data_end is not None:
            bio.seek(self._data_end)
            bio.truncate()

    def counts(self) -> dict[str, int]:
        with self.lock:
            return {t: self.writer.counts[c.id] for t, c in self.connections.items()}

    def close(self) -> None:
        with self.lock:
            if not self.closed:
                self.closed = True
                storage = self.writer.storage
                self._truncate_to_data_end()  # drop the last checkpoint's summary
                self.writer.close()
                storage.bio.really_close()


def _read_custom_data(bag: Path) -> dict[str, str]:
    meta = bag / "metadata.yaml"
    if not meta.exists():
        return {}
    try:
        info = YAML(typ="safe").load(meta.read_text())["rosbag2_bagfile_information"]
        return dict(info.get("custom_data") or {})
    except Exception:
        return {}


def bag_is_complete(bag: Path | str) -> bool:
    """True if metadata.yaml is final and matches a .mcap that ends with a valid summary.

    Checked: the footer magic, a summary that parses, its statistics agreeing with
    metadata.yaml (total and per topic), and every indexed chunk starting with a chunk record
    inside the data section (so a summary can never point past a truncated end).
    """
    bag = Path(bag)
    meta = bag / "metadata.yaml"
    if not meta.exists():
        return False
    try:
        info = YAML(typ="safe").load(meta.read_text())["rosbag2_bagfile_information"]
        topic_counts = {t["topic_metadata"]["name"]: t["message_count"]
                        for t in info.get("topics_with_message_count") or []}
    except Exception:
        return False
    for name in info.get("relative_file_paths", []):
        path = bag / Path(name).name
        if not path.exists() or path.stat().st_size < 8 + 37:
            return False
        with path.open("rb") as f:
            f.seek(-37, os.SEEK_END)  # footer record (1 + 8 + 20 bytes) and magic
            footer = f.read()
            if footer[:9] != b"\x02\x14" + bytes(7) or footer[-8:] != b"\x89MCAP0\r\n":
                return False
            summary_start = int.from_bytes(footer[9:17], "little")
            try:  # killed between writing the summary and metadata.yaml?
                from mcap.reader import make_reader
                f.seek(0)
                summary = make_reader(f).get_summary()
                stats = summary.statistics
                if stats is None or stats.message_count != info.get("message_count"):
                    return False
                per_topic = {}
                for cid, count in stats.channel_message_counts.items():
                    topic = summary.channels[cid].topic
                    per_topic[topic] = per_topic.get(topic, 0) + count
                if {t: c for t, c in per_topic.items() if c} != \
                        {t: c for t, c in topic_counts.items() if c}:
                    return False
                end = summary_start or path.stat().st_size - 37
                for chunk in summary.chunk_indexes:
                    if chunk.chunk_start_offset + chunk.chunk_length > end:
                        return False
                    f.seek(chunk.chunk_start_offset)
                    if f.read(1) != b"\x06":
                        return False
            except Exception:
                return False
    return True


def scan_mcap(path: Path | str):
    """Every complete record of a possibly truncated MCAP: (schemas, channels, messages).

    Reads sequentially with mcap's StreamReader and stops at the first incomplete record, so
    a file cut short by SIGKILL yields everything up to its last flushed chunk.
    """
    from mcap.records import Channel, Message, Schema
    from mcap.stream_reader import StreamReader

    schemas, channels, messages = {}, {}, []
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, record_size_limit=None).records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Message):
                    messages.append(record)
        except Exception:  # EOF or a torn record at the end of a killed recording
            pass
    return schemas, channels, messages


def recover_bag(bag: Path | str, out: Path | str | None = None) -> Path:
    """Rewrite an incomplete bag (killed recorder) into a complete one; returns its path.

    The default output is <bag>_recovered next to the original, which is left untouched.
    """
    from rosbags.rosbag2.metadata import parse_qos

    bag = Path(bag)
    mcaps = sorted(bag.glob("*.mcap")) if bag.is_dir() else [bag]
    if not mcaps:
        raise FileNotFoundError(f"no .mcap file in {bag}")
    out = Path(out) if out is not None else bag.with_name(bag.name + "_recovered")
    if out.exists():
        shutil.rmtree(out)
    typestore = make_typestore()
    custom = _read_custom_data(bag) if bag.is_dir() else {}
    custom.setdefault("recovered_from", str(bag))
    rec = BagRecorder(out, custom_data=custom, typestore=typestore)
    yaml = YAML(typ="safe")
    for path in mcaps:
        schemas, channels, messages = scan_mcap(path)
        register_from_schemas(typestore, {s.name: s.data.decode() for s in schemas.values()})
        topic_of = {}
        for cid, ch in channels.items():
            schema = schemas.get(ch.schema_id)
            if schema is None:
                continue
            qos_text = ch.metadata.get("offered_qos_profiles", "")
            try:
                qos = parse_qos(yaml.load(qos_text) if qos_text else [])
            except Exception:
                qos = []
            if rec.add_topic(ch.topic, schema.name, qos):
                topic_of[cid] = ch.topic
        for m in sorted(messages, key=lambda m: m.log_time):
            if m.channel_id in topic_of:
                rec.write(topic_of[m.channel_id], m.log_time, m.data)
    rec.close()
    return out


# ---------------------------------------------------------------- the ROS side

def _message_class(msgtype: str):
    pkg, kind, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{pkg}.{kind}"), name)


def keep_last_qos(reliable: bool, latched: bool, depth: int):
    """An rclpy keep-last profile: reliable or best effort, transient local or volatile."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=(DurabilityPolicy.TRANSIENT_LOCAL if latched
                    else DurabilityPolicy.VOLATILE))


def subscription_qos(publisher_profiles):
    """The QoS rosbag2 would pick for a recorder: the most compatible with every publisher."""
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

    reliable = bool(publisher_profiles) and all(
        p.reliability == ReliabilityPolicy.RELIABLE for p in publisher_profiles)
    latched = bool(publisher_profiles) and all(
        p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in publisher_profiles)
    # A deep queue rides out the moments the recorder is starved of CPU (rosbag2 keeps the
    # publishers' depth; a Python recorder needs more slack at 500 Hz).
    depth = max([1 if latched else 200] + [int(p.depth) for p in publisher_profiles])
    return keep_last_qos(reliable, latched, depth)


class RecorderNode:
    """Subscribes (raw) to every topic of the graph and writes into a BagRecorder."""

    def __init__(self, node, bag: BagRecorder, topics: list[str] | None = None,
                 exclude=EXCLUDED_BY_DEFAULT, discovery_period: float = 0.5,
                 flush_period: float = 0.5):
        self.node = node
        self.bag = bag
        self.topics = set(topics) if topics else None
        self.exclude = set(exclude)
        self.subscriptions = {}
        self.skipped: set[str] = set()
        self.discover()
        node.create_timer(discovery_period, self.discover)
        node.create_timer(flush_period, self.bag.flush)

    def discover(self) -> None:
        own = self.node.get_fully_qualified_name()
        for topic, types in self.node.get_topic_names_and_types():
            if topic in self.subscriptions or topic in self.skipped:
                continue
            if self.topics is not None and topic not in self.topics:
                continue
            if self.topics is None and topic in self.exclude:
                continue
            infos = [i for i in self.node.get_publishers_info_by_topic(topic)
                     if f"{i.node_namespace.rstrip('/')}/{i.node_name}" != own]
            if not infos:
                continue  # only subscribers so far (or only ourselves): look again later
            msgtype = types[0]
            profiles = [i.qos_profile for i in infos]
            try:
                cls = _message_class(msgtype)
            except (ImportError, AttributeError, ValueError):
                self.node.get_logger().warning(f"skipping {topic}: no Python type {msgtype}")
                self.skipped.add(topic)
                continue
            if not self.bag.add_topic(topic, msgtype, [qos_to_rosbags(p) for p in profiles]):
                self.node.get_logger().warning(f"skipping {topic}: no definition of {msgtype}")
                self.skipped.add(topic)
                continue
            self.subscriptions[topic] = self.node.create_subscription(
                cls, topic, self._callback(topic), subscription_qos(profiles), raw=True)
            self.node.get_logger().info(f"recording {topic} [{msgtype}]")

    def _callback(self, topic: str):
        def on_message(data: bytes) -> None:
            self.bag.write(topic, time.time_ns(), data)
        return on_message


def init_rclpy_stopping_on_signals() -> None:
    """rclpy.init, with SIGINT and SIGTERM shutting rclpy down (spin returns, the bag is
    closed) instead of raising in whatever the main thread runs.

    rclpy's own SIGINT handler chains to Python's, whose KeyboardInterrupt can land between
    rosbags writing a message and counting it: the bag then holds one message more than its
    metadata.yaml says, and bag_is_complete() rightly rejects it.
    """
    import signal

    import rclpy
    from rclpy.signals import SignalHandlerOptions

    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    for number in (signal.SIGINT, signal.SIGTERM):
        signal.signal(number, lambda *_: rclpy.try_shutdown())


def parse_custom(items: list[str]) -> dict[str, str]:
    custom = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise SystemExit(f"--custom expects KEY=VALUE, got {item!r}")
        custom[key] = value
    return custom


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, help="bag folder to create (must not exist)")
    parser.add_argument("--topics", nargs="*", help="record only these topics (default: all)")
    parser.add_argument("--custom", nargs="*", default=[], metavar="KEY=VALUE",
                        help="custom_data entries (scene, seed, method, ...)")
    parser.add_argument("--flush-period", type=float, default=0.5,
                        help="seconds between chunk flushes (kill-safety)")
    args = parser.parse_args(argv)

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import ros_isolation

    ros_isolation.join_graph_locally()  # DDS stays on this machine, in the graph's domain
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from packitin_core.ros_util import spin_until_shutdown

    custom = {"code_version": code_version(), **parse_custom(args.custom)}
    bag = BagRecorder(args.out, custom_data=custom)
    init_rclpy_stopping_on_signals()
    node = rclpy.create_node("packitin_recorder")
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    RecorderNode(node, bag, topics=args.topics, flush_period=args.flush_period)
    node.get_logger().info(f"recording into {args.out}")
    try:
        spin_until_shutdown(executor)
    finally:
        bag.close()
        counts = bag.counts()
        print(f"closed {args.out}: {sum(counts.values())} messages {counts}", flush=True)
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
