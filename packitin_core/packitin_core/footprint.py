"""Footprint geometry in the container frame: the objects' polytopes, their floor shadows, the
object to pack's footprint against them, containment. ROS-free; the one place these tests live.

The frame: x along the container's width, y along its length, z up from the floor.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import mujoco
import numpy as np

from packitin_core.catalogue import Container, ObjectSpec
from packitin_core.scene import PlacedObject, Scene


def quat_from_axis_angle(axis: Sequence[float], angle: float) -> np.ndarray:
    quat = np.zeros(4)
    mujoco.mju_axisAngle2Quat(quat, np.asarray(axis, dtype=float), float(angle))
    return quat


# Cylinders become inscribed prisms: an under-approximation, so a collision found with it is a
# real collision (radial error r (1 - cos(pi / 32)) = 0.2 mm at r = 4 cm).
CYLINDER_SIDES = 32


def rotation_matrix(quat: Sequence[float]) -> np.ndarray:
    matrix = np.zeros(9)
    mujoco.mju_quat2Mat(matrix, np.asarray(quat, dtype=float))
    return matrix.reshape(3, 3)


def _local_vertices(obj: ObjectSpec) -> np.ndarray:
    if obj.shape == "box":
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        return signs * obj.half_extents
    angles = 2.0 * np.pi * np.arange(CYLINDER_SIDES) / CYLINDER_SIDES
    ring = obj.radius * np.column_stack([np.cos(angles), np.sin(angles)])
    half_height = 0.5 * obj.height
    return np.vstack(
        [np.column_stack([ring, np.full(len(ring), z)]) for z in (-half_height, half_height)]
    )


def object_vertices(scene: Scene, placed: PlacedObject) -> np.ndarray:
    """Vertices (container frame) of the object's convex polytope (cylinder: inscribed prism)."""
    world = _local_vertices(scene.spec(placed.name)) @ rotation_matrix(placed.quat).T + placed.pos
    return scene.container.world_to_container(world)


def object_aabb(scene: Scene, placed: PlacedObject) -> tuple[np.ndarray, np.ndarray]:
    """Exact axis-aligned bounds (container frame) of the true object (cylinders exact too)."""
    obj = scene.spec(placed.name)
    rotation = scene.container.rotation.T @ rotation_matrix(placed.quat)  # object -> container
    centre = scene.container.world_to_container(np.asarray(placed.pos))
    if obj.shape == "box":
        half = np.abs(rotation) @ obj.half_extents
    else:
        axis = rotation[:, 2]
        half = np.abs(axis) * 0.5 * obj.height + obj.radius * np.sqrt(
            np.clip(1.0 - axis**2, 0.0, 1.0)
        )
    return centre - half, centre + half


def _convex_hull_2d(points: np.ndarray) -> np.ndarray:
    """Counter-clockwise convex hull (Andrew's monotone chain); collinear points dropped."""
    points = np.unique(np.round(points, 12), axis=0)  # sorted by x, then y
    if len(points) < 3:
        return points

    def cross(o, a, b) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list = []
    for point in points:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], point) <= 0.0:
            lower.pop()
        lower.append(point)
    upper: list = []
    for point in points[::-1]:
        while len(upper) >= 2 and cross(upper[-2], upper[-1], point) <= 0.0:
            upper.pop()
        upper.append(point)
    return np.array(lower[:-1] + upper[:-1])


def slab_shadow(vertices: np.ndarray, z_low: float, z_high: float) -> np.ndarray | None:
    """Shadow on the floor of (convex hull of vertices) cut to z_low <= z <= z_high.

    The cut polytope's vertices are the original vertices inside the slab plus the crossings of
    its edges with the two planes; crossings of every vertex pair contain those, and lie inside
    the polytope, so their hull is exact. Returns a CCW polygon, or None if the cut has no area.
    """
    z = vertices[:, 2]
    pieces = [vertices[(z >= z_low) & (z <= z_high), :2]]
    first, second = np.triu_indices(len(vertices), k=1)
    for plane in (z_low, z_high):
        z_a, z_b = z[first], z[second]
        crossing = (z_a - plane) * (z_b - plane) < 0.0
        t = (plane - z_a[crossing]) / (z_b[crossing] - z_a[crossing])
        a, b = vertices[first[crossing]], vertices[second[crossing]]
        pieces.append((a + t[:, None] * (b - a))[:, :2])
    points = np.vstack(pieces)
    if len(points) < 3:
        return None
    hull = _convex_hull_2d(points)
    if len(hull) < 3:
        return None
    return hull


def shadow_axes(shadow: np.ndarray) -> np.ndarray:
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
        axes = np.vstack([axis_x, axis_y, shadow_axes(shadow)])
        reach = half_x * np.abs(axes @ axis_x) + half_y * np.abs(axes @ axis_y)
        centre = points[near] @ axes.T  # (n, axes)
        projected = shadow @ axes.T  # (k, axes)
        overlap = np.minimum(centre + reach - projected.min(axis=0),
                             projected.max(axis=0) - (centre - reach))
        depths[near, j] = overlap.min(axis=1)
    return depths


def _placement_grid(container: Container, grid: float) -> tuple[np.ndarray, float]:
    """Grid points covering the whole floor, and the largest distance to the nearest one."""
    half_width, half_length = 0.5 * container.width, 0.5 * container.length
    nx = int(math.ceil(container.width / grid)) + 1
    ny = int(math.ceil(container.length / grid)) + 1
    xs = np.linspace(-half_width, half_width, nx)
    ys = np.linspace(-half_length, half_length, ny)
    points = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2)
    covering_radius = 0.5 * math.hypot(xs[1] - xs[0], ys[1] - ys[0])
    return points, covering_radius


def has_collision_free_placement(
    scene: Scene, grid: float = 0.0025, yaws: int = 72, certify: bool = True,
    clearance: float = 0.0, tool_radius: float = 0.0,
) -> bool:
    """Whether the object to pack fits upright on the container floor without touching anything.

    Checks the footprint rectangle against the walls and against the floor shadow of every
    placed object cut to the object's height band (separating-axis test, exact for convex
    polygons), at every point of a `grid`-spaced lattice over the floor and `yaws` yaw angles
    over [0, pi) (the footprint's symmetry).

    certify=True shrinks the footprint by the lattice's covering distance (translation plus
    rotation to the nearest sample, about 3 mm with the defaults), so that False is a
    certificate: no placement exists anywhere in the continuum, not only at the samples. True
    then means a placement exists up to that shrinkage.

    clearance: the footprint is first grown by this much on every side (m): True then means
    the object fits with at least that room all round.

    tool_radius: the footprint's centre also stays this far from every inner wall (m): where
    a tool wider than the object, reaching below the walls' top, can set it down.
    """
    shrink = (_covering_distance(scene, grid, yaws) if certify else 0.0) - clearance
    return _first_free_sample(scene, grid, yaws, shrink, tool_radius) is not None


def find_collision_free_placement(
    scene: Scene, grid: float = 0.0025, yaws: int = 72
) -> PlacedObject | None:
    """An upright pose (world frame) of the object to pack on the floor that collides with
    nothing, at a sample of the same lattice as has_collision_free_placement; None if no
    sample is free."""
    sample = _first_free_sample(scene, grid, yaws, 0.0)
    if sample is None:
        return None
    x, y, yaw = sample
    container = scene.container
    obj = scene.object_to_pack_spec
    centre = container.container_to_world(np.array([x, y, 0.5 * obj.height]))
    quat = np.zeros(4)
    mujoco.mju_mulQuat(
        quat, np.asarray(container.quat, dtype=float), quat_from_axis_angle([0, 0, 1], yaw)
    )
    return PlacedObject(obj.name, tuple(float(c) for c in centre), tuple(float(q) for q in quat))


def _footprint_half_extents(scene: Scene) -> tuple[float, float]:
    obj = scene.object_to_pack_spec
    if obj.shape != "box":  # a cylinder's footprint needs a circle test, not written yet
        raise NotImplementedError("the placement test is implemented for a box object to pack")
    return float(obj.half_extents[0]), float(obj.half_extents[1])


def _covering_distance(scene: Scene, grid: float, yaws: int) -> float:
    """How far any footprint point can be from its place at the nearest lattice sample."""
    _, translation = _placement_grid(scene.container, grid)
    half_diagonal = math.hypot(*_footprint_half_extents(scene))
    return translation + 2.0 * half_diagonal * math.sin(0.25 * np.pi / yaws)


def _first_free_sample(
    scene: Scene, grid: float, yaws: int, shrink: float, tool_radius: float = 0.0
) -> tuple[float, float, float] | None:
    """First lattice sample (x, y, yaw in the container frame) where the footprint, shrunk by
    `shrink`, is inside the walls, its centre at least `tool_radius` from them, and overlaps no
    object's shadow; None if there is none."""
    container = scene.container
    obj = scene.object_to_pack_spec
    half_x, half_y = _footprint_half_extents(scene)
    half_x, half_y = half_x - shrink, half_y - shrink
    if half_x <= 0.0 or half_y <= 0.0:
        raise ValueError(f"grid {grid} / {yaws} yaws too coarse for the footprint of {obj.name}")
    points, _ = _placement_grid(container, grid)
    yaw_values = np.pi * np.arange(yaws) / yaws

    shadows = [shadow for placed in scene.placed_objects
               if (shadow := slab_shadow(object_vertices(scene, placed), 0.0, obj.height))
               is not None]
    for yaw in yaw_values:
        # Walls: the footprint's bounding box must stay within the inner floor (touching is free).
        reach_x = half_x * abs(math.cos(yaw)) + half_y * abs(math.sin(yaw))
        reach_y = half_x * abs(math.sin(yaw)) + half_y * abs(math.cos(yaw))
        inside = np.flatnonzero(
            (np.abs(points[:, 0]) <= 0.5 * container.width - max(reach_x, tool_radius))
            & (np.abs(points[:, 1]) <= 0.5 * container.length - max(reach_y, tool_radius)))
        if not len(inside):
            continue
        if shadows:  # touching is free: overlap depth 0 is not a collision
            depths = footprint_overlaps(shadows, points[inside], yaw, half_x, half_y)
            inside = inside[np.all(depths <= 0.0, axis=1)]
        if len(inside):
            x, y = points[inside[0]]
            return float(x), float(y), float(yaw)
    return None


# Objects may sink this far into walls/floor (MuJoCo's soft contacts) and still count as inside.
CONTAINMENT_TOLERANCE = 0.003


def containment_violations(scene: Scene, tolerance: float = CONTAINMENT_TOLERANCE) -> list[str]:
    """Why placed objects are not inside the container (empty list: all inside).

    Inside = the object's volume within the inner walls and the floor, its top no higher than
    the rim (so stacking is allowed only while everything stays below the rim), and its centre
    below h_max (the paper's t_z < h_max).
    """
    container = scene.container
    half_width, half_length = 0.5 * container.width, 0.5 * container.length
    problems = []
    for placed in scene.placed_objects:
        low, high = object_aabb(scene, placed)
        centre_height = scene.container.world_to_container(np.asarray(placed.pos))[2]
        if low[0] < -half_width - tolerance or high[0] > half_width + tolerance:
            problems.append(f"{placed.name}: outside the walls in x ({low[0]:.3f}..{high[0]:.3f})")
        if low[1] < -half_length - tolerance or high[1] > half_length + tolerance:
            problems.append(f"{placed.name}: outside the walls in y ({low[1]:.3f}..{high[1]:.3f})")
        if low[2] < -tolerance:
            problems.append(f"{placed.name}: below the floor (bottom at {low[2]:.3f})")
        if high[2] > container.wall_height + tolerance:
            problems.append(f"{placed.name}: sticks out above the rim (top at {high[2]:.3f})")
        if centre_height >= container.h_max:
            problems.append(f"{placed.name}: centre {centre_height:.3f} not below h_max")
    return problems
