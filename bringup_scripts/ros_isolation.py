"""Keep ROS 2 traffic on this machine and apart from other runs, and manage node processes.

Every script and test of PackItIn goes through this module before it creates a ROS context or
starts a node process: discovery is limited to localhost, and each run gets its own random
ROS_DOMAIN_ID so parallel runs (tests, benchmark workers) never see each other.
"""

from __future__ import annotations

import ctypes
import functools
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

# Fast DDS computes its ports from the domain id; 1..101 stays clear of the ephemeral port range.
DOMAIN_ID_RANGE = (1, 101)


def random_domain_id() -> int:
    return random.SystemRandom().randint(*DOMAIN_ID_RANGE)


def distinct_domain_ids(count: int) -> list[int]:
    """`count` different random domain ids (graphs that run side by side must not share one)."""
    low, high = DOMAIN_ID_RANGE
    return random.SystemRandom().sample(range(low, high + 1), count)


def isolated_ros_env(base: dict | None = None, domain_id: int | None = None) -> dict:
    """A copy of base (default os.environ) with localhost-only discovery and a domain id."""
    env = dict(os.environ if base is None else base)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env.pop("ROS_LOCALHOST_ONLY", None)  # deprecated, and it conflicts with the range above
    env["ROS_DOMAIN_ID"] = str(random_domain_id() if domain_id is None else domain_id)
    # ament_index lookups (package share folders) need the prefix the packages are installed in.
    prefixes = [p for p in env.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    if sys.prefix not in prefixes:
        prefixes.insert(0, sys.prefix)
    env["AMENT_PREFIX_PATH"] = os.pathsep.join(prefixes)
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


def isolate_this_process(domain_id: int | None = None) -> int:
    """Apply isolated_ros_env to this process (before rclpy.init); returns the domain id."""
    env = isolated_ros_env(domain_id=domain_id)
    for key in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID", "AMENT_PREFIX_PATH"):
        os.environ[key] = env[key]
    os.environ.pop("ROS_LOCALHOST_ONLY", None)
    return int(env["ROS_DOMAIN_ID"])


def join_graph_locally() -> int:
    """For tools that join an existing graph (recorder, replay): keep the caller's
    ROS_DOMAIN_ID (the graph's; 0 when unset, as ROS does) but never leave this machine."""
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    os.environ.pop("ROS_LOCALHOST_ONLY", None)
    prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    if sys.prefix not in prefixes:
        os.environ["AMENT_PREFIX_PATH"] = os.pathsep.join([sys.prefix, *prefixes])
    return int(os.environ.get("ROS_DOMAIN_ID", "0") or 0)


# A DDS participant id of its own for each process (see NodeProcesses): a Fast DDS XML profile.
PARTICIPANT_PROFILE = """<?xml version="1.0" encoding="UTF-8" ?>
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <participant profile_name="packitin_process" is_default_profile="true">
    <rtps><participantID>{participant_id}</participantID></rtps>
  </participant>
</profiles>
"""
FIRST_OWN_PARTICIPANT = 10  # above the ids Fast DDS hands out itself (lowest free from 0)
LAST_OWN_PARTICIPANT = 53   # ports 7400 + 250 domain + 11 + 2 id stay under 32768 (domain <= 101)


class NodeProcesses:
    """Node processes started in their own process groups, all stopped by stop_all().

    Each process writes its output to <log_dir>/<name>.log. Use as a context manager so the
    processes are killed even when the caller fails.

    own_participant_ids: once a process of the group was stopped, give every process started
    a DDS participant id no process had before. Fast DDS would give it the lowest free id, the
    stopped one's, and so that one's shared-memory port, which after a SIGKILL can stay deaf to
    some writers (eProsima/Fast-DDS#2057, #5469): where processes are killed and started again.
    The processes started before keep Fast DDS's own ids.
    """

    def __init__(self, env: dict, log_dir: Path, own_participant_ids: bool = False):
        self.env = env
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self._procs: dict[str, subprocess.Popen] = {}
        self._next_participant = FIRST_OWN_PARTICIPANT if own_participant_ids else None
        self._stopped_any = False

    def _participant_env(self) -> dict:
        if self._next_participant is None or not self._stopped_any:
            return {}
        if self._next_participant > LAST_OWN_PARTICIPANT:
            raise RuntimeError("this process group has used up its DDS participant ids")
        profile = self.log_dir / f"participant_{self._next_participant}.xml"
        profile.write_text(PARTICIPANT_PROFILE.format(participant_id=self._next_participant))
        self._next_participant += 1
        return {"FASTRTPS_DEFAULT_PROFILES_FILE": str(profile)}

    def start(self, name: str, argv: list[str]) -> subprocess.Popen:
        if name in self._procs:
            raise ValueError(f"a process named {name!r} is already running")
        env = self.env | self._participant_env()
        log = open(self.log_dir / f"{name}.log", "wb")
        proc = subprocess.Popen(
            argv, env=env, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            start_new_session=True,  # own process group: children die with it
            preexec_fn=functools.partial(_prepare_child, os.getpid()))
        log.close()
        self._procs[name] = proc
        return proc

    def log_text(self, name: str) -> str:
        path = self.log_dir / f"{name}.log"
        return path.read_text(errors="replace") if path.exists() else ""

    def running(self) -> dict[str, int]:
        """name -> pid of the processes started and not yet stopped."""
        return {name: proc.pid for name, proc in self._procs.items()}

    def all_logs(self) -> str:
        """Every process log of this group, each under a header line."""
        return "\n".join(f"--- {path.stem} ---\n{path.read_text(errors='replace')}"
                         for path in sorted(self.log_dir.glob("*.log")))

    def stop(self, name: str, sig: int = signal.SIGINT, timeout: float = 5.0) -> int | None:
        """Stop one process: sig first (SIGINT lets rclpy shut down), then SIGKILL."""
        proc = self._procs.pop(name)
        self._stopped_any = True
        if proc.poll() is None:
            _signal_group(proc, sig)
            try:
                proc.wait(timeout)
            except subprocess.TimeoutExpired:
                _signal_group(proc, signal.SIGKILL)
                proc.wait()
        else:
            _signal_group(proc, signal.SIGKILL)  # the leader is gone; its children may not be
        return proc.returncode

    def stop_all(self, timeout: float = 5.0) -> None:
        deadline = time.monotonic() + timeout
        for proc in self._procs.values():
            if proc.poll() is None:
                _signal_group(proc, signal.SIGINT)
        for name in list(self._procs):
            proc = self._procs[name]
            try:
                proc.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
            self.stop(name, signal.SIGKILL, timeout=1.0)

    def __enter__(self) -> NodeProcesses:
        return self

    def __exit__(self, *exc) -> None:
        self.stop_all()


def _prepare_child(parent_pid: int) -> None:
    """In the child, before exec: SIGINT and SIGTERM back to their defaults, and SIGINT when
    the parent dies.

    A shell running us in the background (`cmd &`) starts us with SIGINT ignored, which
    children inherit; a node that ignores SIGINT cannot shut down cleanly (a recorder would
    not close its bag). And a parent killed outright (SIGKILL, e.g. a test's timeout) stops
    nothing: its nodes, each in a session of its own, ran on as orphans and loaded the machine
    until they were found. The kernel now sends them SIGINT (a clean shutdown) instead. Linux
    sends it when the thread that started the child ends, so start nodes from a thread that
    outlives them (NodeProcesses' callers stop their nodes before their threads end)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if _prctl is None:  # not Linux: no such safety net
        return
    _prctl(PR_SET_PDEATHSIG, int(signal.SIGINT), 0, 0, 0)
    if os.getppid() != parent_pid:  # the parent died before prctl: nobody will stop us
        os._exit(1)


PR_SET_PDEATHSIG = 1  # linux/prctl.h


def _load_prctl():
    """libc's prctl, loaded here in the parent: a child between fork and exec must not dlopen
    (another thread of the parent may have held the loader's lock at the fork)."""
    try:
        return ctypes.CDLL(None).prctl
    except (OSError, AttributeError):
        return None


_prctl = _load_prctl()


def _signal_group(proc: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(proc.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass
