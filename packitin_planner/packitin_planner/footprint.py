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

from packitin_sim.scene import Scene, object_vertices, slab_shadow


def _shadow_axes(shadow: np.ndarray) -> np.ndarray:
    """Unit edge normals of a convex polygon (k, 2): its separating axes."""
    edges = np.roll(shadow, -1, axis=0) - shadow
    normals = np.column_stack([edges[:, 1], -edges[:, 0]])
    return normals / np.linalg.norm(normals, axis=1, keepdims=True)


def footprint_overlaps(shadows: list[np.ndarray], points: np.ndarray, yaw: float,
                       half_x: float, half_y: float) -> np.ndarray:
    """(n_points, n_shadows) how deep a half_x by half_y rectangle at each point (container
    frame x, y) and yaw overlaps each convex shadow: the smallest overlap over the separating
    axes (m), the way out; negative where they are apart, by at least that much."""
    cos_yaw, sin_yaw = np.cos(yaw), np.sin(yaw)
    axis_x, axis_y = np.array([cos_yaw, sin_yaw]), np.array([-sin_yaw, cos_yaw])
    reach_x = half_x * abs(cos_yaw) + half_y * abs(sin_yaw)  # the footprint's bounding box
    reach_y = half_x * abs(sin_yaw) + half_y * abs(cos_yaw)
    depths = np.empty((len(points), len(shadows)))
    for j, shadow in enumerate(shadows):
        # Bounding boxes first: apart by their gap at least; only the rest needs every axis.
        gap = np.maximum.reduce([shadow[:, 0].min() - (points[:, 0] + reach_x),
                                 points[:, 0] - reach_x - shadow[:, 0].max(),
                                 shadow[:, 1].min() - (points[:, 1] + reach_y),
                                 points[:, 1] - reach_y - shadow[:, 1].max()])
        depths[:, j] = -gap
        near = np.flatnonzero(gap < 0.0)
        if not len(near):
            continue
        axes = np.vstack([axis_x, axis_y, _shadow_axes(shadow)])
        reach = half_x * np.abs(axes @ axis_x) + half_y * np.abs(axes @ axis_y)
        centre = points[near] @ axes.T  # (n, axes)
        projected = shadow @ axes.T  # (k, axes)
        overlap = np.minimum(centre + reach - projected.min(axis=0),
                             projected.max(axis=0) - (centre - reach))
        depths[near, j] = overlap.min(axis=1)
    return depths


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
