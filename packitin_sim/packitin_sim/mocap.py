"""Emulated OptiTrack: object poses per frame, with occlusion by the robot and the held object.

A body is seen when at least one camera has a clear line of sight to it: a ray from the camera
to the body's centre that hits no robot geom and no geom of the held object on the way. A body
that no camera sees is reported with valid=False and its last seen pose, as a driver would keep
sending a stale pose. Seen poses get optional Gaussian noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np


@dataclass
class MocapBodyReading:
    name: str
    pos: np.ndarray    # (3,) m, world frame
    quat: np.ndarray   # (4,) w, x, y, z
    valid: bool


def default_camera_positions(centre: np.ndarray, radius: float = 1.6, height: float = 2.2,
                             count: int = 6) -> np.ndarray:
    """Cameras on a ring above the work area, as an OptiTrack rig is mounted."""
    angles = np.linspace(0.0, 2.0 * np.pi, count, endpoint=False)
    ring = np.stack([np.cos(angles), np.sin(angles), np.zeros(count)], axis=1) * radius
    return ring + np.array([centre[0], centre[1], height])


class MocapSystem:
    """Reads the tracked bodies of a MuJoCo scene as a mocap system would see them."""

    def __init__(self, model: mujoco.MjModel, tracked_bodies: list[str],
                 occluder_bodies: list[str], camera_positions: np.ndarray,
                 position_noise: float = 0.0, rotation_noise: float = 0.0,
                 occlusion: bool = True, seed: int = 0, min_rays_start: int = 1,
                 min_rays_continue: int = 1, markers_on_top: bool = False,
                 opaque_static: bool = False):
        self.model = model
        self.names = list(tracked_bodies)
        self.body_ids = np.array([_body_id(model, n) for n in self.names], dtype=int)
        occluder_ids = {_body_id(model, n) for n in occluder_bodies}
        # Every geom of an occluding body or of its descendants (a link's subtree).
        self._occluder_geom = np.zeros(model.ngeom, dtype=bool)
        for geom in range(model.ngeom):
            body = int(model.geom_bodyid[geom])
            while body > 0:
                if body in occluder_ids:
                    self._occluder_geom[geom] = True
                    break
                body = int(model.body_parentid[body])
        # Static geoms (the container's walls, the floor) block the view too, or cameras look
        # through them.
        self.opaque_static = bool(opaque_static)
        if self.opaque_static:
            self._occluder_geom |= model.body_weldid[model.geom_bodyid] == 0
        # Where the cameras look: the body's centre, or the centre of its top face (where an
        # OptiTrack rigid body's markers sit), in the body's frame.
        self._marker_offset = np.zeros((len(self.names), 3))
        if markers_on_top:
            for i, body in enumerate(self.body_ids):
                self._marker_offset[i, 2] = _top_height(model, int(body))
        self.cameras = np.asarray(camera_positions, dtype=float).reshape(-1, 3)
        # As OptiTrack's Motive reconstructs (its "minimum rays to start / to continue"): a
        # body is found when that many cameras see it and kept while fewer still do.
        for name, rays in (("min_rays_start", min_rays_start),
                           ("min_rays_continue", min_rays_continue)):
            if not 1 <= int(rays) <= len(self.cameras):
                raise ValueError(f"{name} must be from 1 to the {len(self.cameras)} cameras, "
                                 f"not {rays}")
        self.min_rays_start, self.min_rays_continue = int(min_rays_start), int(min_rays_continue)
        self._tracked = np.zeros(len(self.names), dtype=bool)
        self.position_noise = float(position_noise)
        self.rotation_noise = float(rotation_noise)
        self.occlusion = occlusion
        self._rng = np.random.default_rng(seed)
        self._last_pos = np.zeros((len(self.names), 3))
        self._last_quat = np.tile([1.0, 0.0, 0.0, 0.0], (len(self.names), 1))

    def is_seen(self, data: mujoco.MjData, index: int) -> bool:
        """True when enough cameras' rays to the body (its centre, or its top face with
        markers_on_top) reach it unblocked: min_rays_continue if it was seen in the last frame
        read, else min_rays_start."""
        if not self.occlusion:
            return True
        needed = self.min_rays_continue if self._tracked[index] else self.min_rays_start
        body = int(self.body_ids[index])
        target = data.xpos[body] + data.xmat[body].reshape(3, 3) @ self._marker_offset[index]
        geom_id = np.zeros(1, dtype=np.int32)
        seeing = 0
        for camera in self.cameras:
            direction = target - camera
            distance = float(np.linalg.norm(direction))
            hit = mujoco.mj_ray(self.model, data, camera, direction / distance, None,
                                int(self.opaque_static), body, geom_id)
            blocked = hit >= 0 and hit < distance and self._occluder_geom[geom_id[0]]
            if not blocked:
                seeing += 1
                if seeing >= needed:
                    return True
        return False

    def read(self, data: mujoco.MjData) -> list[MocapBodyReading]:
        readings = []
        for i, name in enumerate(self.names):
            body = int(self.body_ids[i])
            seen = self._tracked[i] = self.is_seen(data, i)
            if seen:
                pos = data.xpos[body].copy()
                quat = data.xquat[body].copy()
                if self.position_noise > 0:
                    pos += self._rng.normal(0.0, self.position_noise, 3)
                if self.rotation_noise > 0:
                    quat = _perturb(quat, self._rng.normal(0.0, self.rotation_noise, 3))
                self._last_pos[i], self._last_quat[i] = pos, quat
                readings.append(MocapBodyReading(name, pos, quat, True))
            else:
                readings.append(MocapBodyReading(name, self._last_pos[i].copy(),
                                                 self._last_quat[i].copy(), False))
        return readings


def _top_height(model: mujoco.MjModel, body: int) -> float:
    """Height of the body's top (the highest corner of its geoms' boxes) over its origin, in
    its own frame; a hair below, so that a ray to it ends inside the body's own geom."""
    top = 0.0
    for geom in np.flatnonzero(model.geom_bodyid == body):
        centre, half = model.geom_aabb[geom, :3], model.geom_aabb[geom, 3:]
        corners = centre + half * np.array(np.meshgrid(*[[-1.0, 1.0]] * 3)).reshape(3, -1).T
        rotation = np.zeros(9)
        mujoco.mju_quat2Mat(rotation, model.geom_quat[geom])
        z = corners @ rotation.reshape(3, 3).T[:, 2] + model.geom_pos[geom, 2]
        top = max(top, float(z.max()))
    return max(0.0, top - 1e-3)


def _body_id(model: mujoco.MjModel, name: str) -> int:
    body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
    if body < 0:
        raise ValueError(f"no body named {name!r} in the model")
    return body


def _perturb(quat: np.ndarray, rotation_vector: np.ndarray) -> np.ndarray:
    delta = np.zeros(4)
    mujoco.mju_axisAngle2Quat(delta, rotation_vector / (np.linalg.norm(rotation_vector) + 1e-12),
                              float(np.linalg.norm(rotation_vector)))
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, delta, quat)
    return out
