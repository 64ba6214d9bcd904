"""Mocap poses to our motion-capture frames without ROS: registration, validity from staleness.

Drivers (natnet_ros2, vrpn_mocap, mocap4ros2) publish poses in the mocap system's frame and say
nothing when a body is lost: some keep sending the last pose, some go silent. Here a body is
valid only while fresh poses keep arriving (within `timeout` of receipt), and poses go to our
`world` (the robot base) either by a fixed transform (the mocap frame's pose in the world) or
through the container: with `container_body` tracked, world <- mocap is the container's pose
in the world (from /scene) times the inverse of its measured pose, so the objects are placed
relative to the container as the cameras see them and no robot-to-mocap calibration is needed.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from packitin_core.poses import PoseError, check_pose

IDENTITY_QUAT = np.array([1.0, 0.0, 0.0, 0.0])


@dataclass(frozen=True)
class Transform:
    """A rigid transform: x' = rotate(quat, x) + pos; quat is (w, x, y, z)."""

    pos: np.ndarray
    quat: np.ndarray

    @staticmethod
    def identity() -> Transform:
        return Transform(np.zeros(3), IDENTITY_QUAT.copy())

    @staticmethod
    def from_list(values: Sequence[float]) -> Transform:
        """From [x, y, z, qw, qx, qy, qz]."""
        values = np.asarray(values, dtype=float)
        if values.shape != (7,) or not np.all(np.isfinite(values)):
            raise ValueError("a transform is 7 finite numbers: x, y, z, qw, qx, qy, qz")
        norm = float(np.linalg.norm(values[3:]))
        if abs(norm - 1.0) > 1e-3:
            raise ValueError(f"the transform's quaternion has norm {norm:.4f}, not 1")
        return Transform(values[:3].copy(), values[3:] / norm)

    def __mul__(self, other: Transform) -> Transform:
        quat, pos = np.zeros(4), np.zeros(3)
        mujoco.mju_mulQuat(quat, self.quat, other.quat)
        mujoco.mju_rotVecQuat(pos, other.pos, self.quat)
        return Transform(pos + self.pos, quat / np.linalg.norm(quat))

    def inverse(self) -> Transform:
        quat, pos = np.zeros(4), np.zeros(3)
        mujoco.mju_negQuat(quat, self.quat)
        mujoco.mju_rotVecQuat(pos, -self.pos, quat)
        return Transform(pos, quat)


@dataclass
class BodyReading:
    name: str
    pos: np.ndarray     # world frame
    quat: np.ndarray    # (w, x, y, z)
    valid: bool


@dataclass
class _Track:
    pose: Transform | None = None       # latest accepted pose, mocap frame
    received: float = -math.inf         # when it arrived (the bridge's clock)
    lost: bool = False                  # the driver itself said so (NaN / zero pose)
    last_world: Transform | None = None  # reported while invalid


class MocapRelay:
    """Latest pose per body; frames of every body with validity from staleness."""

    def __init__(self, bodies: Sequence[str], timeout: float, *, container_body: str = "",
                 mocap_in_world: Transform | None = None, quaternion_tolerance: float = 0.01):
        if timeout <= 0:
            raise ValueError("the mocap timeout must be positive")
        self.bodies = [b for b in bodies if b != container_body]
        self.container_body = container_body
        self.timeout = float(timeout)
        self.tolerance = float(quaternion_tolerance)
        self.mocap_in_world = mocap_in_world or Transform.identity()
        self.container_in_world: Transform | None = None
        self._tracks = {b: _Track() for b in [*self.bodies, container_body] if b}
        self._registration: Transform | None = None if container_body else self.mocap_in_world

    @property
    def tracked(self) -> list[str]:
        """Every body whose poses come in (the container's included)."""
        return list(self._tracks)

    def set_container_in_world(self, pose: Transform) -> None:
        self.container_in_world = pose
        self._update_registration()

    def add(self, name: str, pos, quat, received: float) -> None:
        """A pose in the mocap frame; PoseError for unknown bodies or bad poses. A driver's
        'lost' pose (zero quaternion) marks the body lost instead."""
        track = self._tracks.get(name)
        if track is None:
            raise PoseError("unknown_body", f"unknown body {name!r} (tracked: {self.tracked})")
        quat_array = np.asarray(quat, dtype=float).reshape(-1)
        if quat_array.shape == (4,) and np.all(quat_array == 0.0):
            track.lost = True
            return
        pos, quat = check_pose(name, pos, quat, self.tolerance)
        track.pose, track.received, track.lost = Transform(pos, quat), float(received), False
        if name == self.container_body:
            self._update_registration()

    def mark_lost(self, name: str) -> None:
        track = self._tracks.get(name)
        if track is not None:
            track.lost = True

    def _update_registration(self) -> None:
        if not self.container_body:
            return
        track = self._tracks[self.container_body]
        if track.pose is not None and self.container_in_world is not None:
            # The container stands still: its latest sighting keeps registering the frame.
            self._registration = self.container_in_world * track.pose.inverse()

    def fresh(self, name: str, now: float) -> bool:
        track = self._tracks[name]
        return track.pose is not None and not track.lost and now - track.received <= self.timeout

    def frame(self, now: float) -> list[BodyReading]:
        """Every body (not the container) in the world frame; invalid when stale, lost or not
        yet registered, with the last valid world pose (or the origin if never seen)."""
        readings = []
        for name in self.bodies:
            track = self._tracks[name]
            valid = self._registration is not None and self.fresh(name, now)
            if valid:
                track.last_world = self._registration * track.pose
            shown = track.last_world or Transform.identity()
            readings.append(BodyReading(name, shown.pos, shown.quat, valid))
        return readings
