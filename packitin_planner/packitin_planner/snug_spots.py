"""Where the object to pack fits, or nearly fits, from the objects' geometry alone. ROS-free.

The planner's uniform samples rarely land in a snug gap: in generated scenes the free spots of
the carton are often a handful of 2.5 mm lattice points at one yaw, and the physics of a near
miss pushes the neighbours aside (cheap in J) where a carton coming down from above lands on
their tops instead. This finds the floor poses whose footprint overlaps the objects' floor
shadows (cut to the object's height band) least: the planner's fallback candidates, scored and
brought down when every sample it brought down stayed up.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from packitin_core.footprint import footprint_overlaps, object_vertices, slab_shadow
from packitin_core.scene import Scene


def snug_spots(scene: Scene, room: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
               count: int, grid: float = 0.0025, yaws: int = 72,
               spacing: float = 0.01) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Up to `count` floor poses (container-frame x, y (n, 2), yaw (n,)) of the object to pack
    whose deepest overlap with the placed objects (at their poses in `scene`) is smallest, or
    whose room to them and to the edge of the sampling room is largest, at least `spacing`
    apart, and that depth (m; negative: room). room(yaws) gives how far the centre may go from
    the floor's centre along x and y at each yaw (the planner's sampling room); yaws cover
    [-pi/2, pi/2), the footprint's symmetry."""
    obj = scene.object_to_pack_spec
    half_x, half_y = (float(h) for h in obj.half_extents[:2])
    shadows = [s for s in (slab_shadow(object_vertices(scene, placed), 0.0, obj.height)
                           for placed in scene.placed_objects) if s is not None]
    yaw_values = np.pi * np.arange(yaws) / yaws - 0.5 * np.pi
    room_x, room_y = room(yaw_values)
    xy, headings, deepest = [], [], []
    for yaw, rx, ry in zip(yaw_values, room_x, room_y, strict=True):
        xs = np.arange(-rx, rx + 1e-9, grid) if rx > 0 else np.zeros(1)
        ys = np.arange(-ry, ry + 1e-9, grid) if ry > 0 else np.zeros(1)
        points = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2)
        worst = np.maximum(np.abs(points[:, 0]) - rx, np.abs(points[:, 1]) - ry)
        if shadows:
            worst = np.maximum(worst, footprint_overlaps(shadows, points, yaw, half_x,
                                                         half_y).max(axis=1))
        xy.append(points)
        headings.append(np.full(len(points), yaw))
        deepest.append(worst)
    xy, headings, deepest = np.concatenate(xy), np.concatenate(headings), np.concatenate(deepest)
    chosen: list[int] = []
    left = deepest.copy()
    while len(chosen) < count and np.isfinite(left).any():
        best = int(np.argmin(left))  # first of equals: deterministic
        chosen.append(best)
        left[np.hypot(*(xy - xy[best]).T) < spacing] = np.inf
    chosen_ = np.array(chosen, dtype=int)
    return xy[chosen_], headings[chosen_], deepest[chosen_]
