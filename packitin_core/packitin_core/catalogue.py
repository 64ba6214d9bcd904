"""Object catalogue: the container, the object to pack and the distractors, and their MuJoCo bodies.

ROS-free. The catalogue is a YAML file (default: the packaged ``config/catalogue.yaml``); every
entry is validated on load so that a typo fails loudly with the entry and field it concerns.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import yaml

DEFAULT_CATALOGUE_PATH = Path(__file__).resolve().parent.parent / "config" / "catalogue.yaml"

SHAPES = ("box", "cylinder")
DEFAULT_RGBA = (0.6, 0.6, 0.6, 1.0)

# condim 4 = sliding + torsional friction. Torsional friction resists spinning about the contact
# normal, which a pushed carton or an upright can really has and which a single MuJoCo contact
# point would otherwise lack. Rolling friction (condim 6) is left out: cans do roll, and it costs
# two more constraint rows per contact in every finite-difference call of the MPC.
CONTACT_CONDIM = 4
TORSIONAL_FRICTION = 0.005  # m, MuJoCo's default
ROLLING_FRICTION = 0.0001  # m, unused with condim 4, kept at MuJoCo's default

_OBJECT_KEYS_REQUIRED = ("name", "shape", "size", "mass", "friction")
_OBJECT_KEYS_OPTIONAL = ("rgba",)
_CONTAINER_KEYS_REQUIRED = ("size", "wall_thickness", "h_max", "pose")
_CONTAINER_KEYS_OPTIONAL = ("friction", "rgba")


# --------------------------------------------------------------------------------------------
# Validation helpers: every message names the entry ("where") and the offending field.


def _check_keys(data: Any, required: Sequence[str], optional: Sequence[str], where: str) -> None:
    if not isinstance(data, dict):
        raise ValueError(f"{where}: expected a mapping, got {type(data).__name__}: {data!r}")
    missing = [key for key in required if key not in data]
    if missing:
        raise ValueError(f"{where}: missing key(s) {missing}; required: {list(required)}")
    unknown = [key for key in data if key not in required and key not in optional]
    if unknown:
        raise ValueError(
            f"{where}: unknown key(s) {unknown}; allowed: {list(required) + list(optional)}"
        )


def _number(value: Any, where: str, key: str, positive: bool = True) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{where}: {key} must be a number, got {value!r}")
    number = float(value)
    if not math.isfinite(number) or (positive and number <= 0.0):
        raise ValueError(f"{where}: {key} must be a positive finite number, got {value!r}")
    return number


def _vector(value: Any, length: int, where: str, key: str, positive: bool = False) -> tuple:
    if not isinstance(value, (list, tuple)) or len(value) != length:
        raise ValueError(f"{where}: {key} must be a list of {length} numbers, got {value!r}")
    return tuple(_number(v, where, key, positive=positive) for v in value)


def _unit_quaternion(value: Any, where: str) -> tuple[float, float, float, float]:
    quat = np.array(_vector(value, 4, where, "quat"))
    norm = float(np.linalg.norm(quat))
    if norm < 1e-9:
        raise ValueError(f"{where}: quat must be a non-zero quaternion (w, x, y, z), got {value!r}")
    return tuple(float(q) for q in quat / norm)


def _rgba(value: Any, where: str) -> tuple[float, float, float, float]:
    rgba = _vector(value, 4, where, "rgba")
    if any(not 0.0 <= channel <= 1.0 for channel in rgba):
        raise ValueError(f"{where}: rgba channels must be in [0, 1], got {value!r}")
    return rgba


# --------------------------------------------------------------------------------------------
# Data classes


@dataclass(frozen=True)
class ObjectSpec:
    """Geometry and physical properties of one object.

    size: box -> full extents (x, y, z); cylinder -> (radius, height), the axis along local z.
    """

    name: str
    shape: str
    size: tuple[float, ...]
    mass: float
    friction: float
    rgba: tuple[float, float, float, float] = DEFAULT_RGBA

    @property
    def half_extents(self) -> np.ndarray:
        """Half extents of the local bounding box (cylinder: radius, radius, height / 2)."""
        if self.shape == "box":
            return 0.5 * np.array(self.size)
        radius, height = self.size
        return np.array([radius, radius, 0.5 * height])

    @property
    def size_xyz(self) -> tuple[float, float, float]:
        """Full local extents as in ObjectDescription.size (cylinder: radius, radius, height)."""
        if self.shape == "box":
            return tuple(self.size)
        radius, height = self.size
        return (radius, radius, height)

    @property
    def radius(self) -> float:
        if self.shape != "cylinder":
            raise AttributeError(f"{self.name} is a {self.shape}; only cylinders have a radius")
        return self.size[0]

    @property
    def height(self) -> float:
        """Extent along the local z axis (the height when standing upright)."""
        return self.size[2] if self.shape == "box" else self.size[1]

    @property
    def bounding_radius(self) -> float:
        """Radius of the smallest sphere about the centre that holds the object."""
        if self.shape == "box":
            return 0.5 * float(np.linalg.norm(self.size))
        return math.hypot(self.size[0], 0.5 * self.size[1])

    @property
    def mujoco_geom_size(self) -> list[float]:
        """MuJoCo geom size: box half extents, cylinder (radius, half height)."""
        if self.shape == "box":
            return [0.5 * s for s in self.size]
        return [self.size[0], 0.5 * self.size[1], 0.0]

    @classmethod
    def from_dict(cls, data: Any, where: str = "object") -> ObjectSpec:
        _check_keys(data, _OBJECT_KEYS_REQUIRED, _OBJECT_KEYS_OPTIONAL, where)
        name = data["name"]
        if not isinstance(name, str) or not name.strip():
            raise ValueError(f"{where}: name must be a non-empty string, got {name!r}")
        where = f"{where} '{name}'"
        shape = data["shape"]
        if shape not in SHAPES:
            raise ValueError(f"{where}: unknown shape {shape!r}; expected one of {list(SHAPES)}")
        size_length = 3 if shape == "box" else 2
        size_meaning = "full extents [x, y, z]" if shape == "box" else "[radius, height]"
        size = data["size"]
        if not isinstance(size, (list, tuple)) or len(size) != size_length:
            raise ValueError(f"{where}: a {shape} size is {size_meaning}, got {size!r}")
        return cls(
            name=name,
            shape=shape,
            size=_vector(size, size_length, where, "size", positive=True),
            mass=_number(data["mass"], where, "mass"),
            friction=_number(data["friction"], where, "friction"),
            rgba=_rgba(data.get("rgba", DEFAULT_RGBA), where),
        )

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "shape": self.shape,
            "size": [float(s) for s in self.size],
            "mass": float(self.mass),
            "friction": float(self.friction),
            "rgba": [float(c) for c in self.rgba],
        }


@dataclass(frozen=True)
class Container:
    """An open box: a floor and four walls around an inner W x L floor.

    pos/quat: pose of the centre of the inner floor surface in the world; the container frame
    has x along the width, y along the length, z up from the floor.
    """

    size: tuple[float, float, float]  # inner width (x), inner length (y), wall height (z)
    wall_thickness: float
    h_max: float  # an object is inside when its centre is below this height above the floor
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    friction: float = 0.4
    rgba: tuple[float, float, float, float] = (0.55, 0.6, 0.65, 1.0)

    @property
    def width(self) -> float:
        return self.size[0]

    @property
    def length(self) -> float:
        return self.size[1]

    @property
    def wall_height(self) -> float:
        return self.size[2]

    @property
    def rotation(self) -> np.ndarray:
        """Rotation matrix from the container frame to the world frame."""
        matrix = np.zeros(9)
        mujoco.mju_quat2Mat(matrix, np.asarray(self.quat, dtype=float))
        return matrix.reshape(3, 3)

    def world_to_container(self, points: np.ndarray) -> np.ndarray:
        """Express world points (..., 3) in the container frame."""
        return (np.asarray(points, dtype=float) - np.asarray(self.pos)) @ self.rotation

    def container_to_world(self, points: np.ndarray) -> np.ndarray:
        """Express container-frame points (..., 3) in the world frame."""
        return np.asarray(points, dtype=float) @ self.rotation.T + np.asarray(self.pos)

    @classmethod
    def from_dict(cls, data: Any, where: str = "container") -> Container:
        _check_keys(data, _CONTAINER_KEYS_REQUIRED, _CONTAINER_KEYS_OPTIONAL, where)
        pose = data["pose"]
        _check_keys(pose, ("pos", "quat"), (), f"{where}.pose")
        return cls(
            size=_vector(data["size"], 3, where, "size", positive=True),
            wall_thickness=_number(data["wall_thickness"], where, "wall_thickness"),
            h_max=_number(data["h_max"], where, "h_max"),
            pos=_vector(pose["pos"], 3, f"{where}.pose", "pos"),
            quat=_unit_quaternion(pose["quat"], f"{where}.pose"),
            friction=_number(data.get("friction", cls.friction), where, "friction"),
            rgba=_rgba(data.get("rgba", cls.rgba), where),
        )

    def to_dict(self) -> dict:
        return {
            "size": [float(s) for s in self.size],
            "wall_thickness": float(self.wall_thickness),
            "h_max": float(self.h_max),
            "friction": float(self.friction),
            "rgba": [float(c) for c in self.rgba],
            "pose": {"pos": [float(p) for p in self.pos], "quat": [float(q) for q in self.quat]},
        }


@dataclass(frozen=True)
class Catalogue:
    container: Container
    object_to_pack: ObjectSpec
    distractors: list[ObjectSpec] = field(default_factory=list)
    source: str = "<memory>"

    @property
    def objects(self) -> list[ObjectSpec]:
        """The object to pack followed by the distractors."""
        return [self.object_to_pack, *self.distractors]

    @property
    def names(self) -> list[str]:
        return [obj.name for obj in self.objects]

    def get(self, name: str) -> ObjectSpec:
        for obj in self.objects:
            if obj.name == name:
                return obj
        raise KeyError(f"no object {name!r} in catalogue {self.source}; known: {self.names}")

    @classmethod
    def from_dict(cls, data: Any, source: str = "<memory>") -> Catalogue:
        _check_keys(data, ("container", "object_to_pack", "distractors"), (), source)
        container = Container.from_dict(data["container"], f"{source}: container")
        object_to_pack = ObjectSpec.from_dict(data["object_to_pack"], f"{source}: object_to_pack")
        entries = data["distractors"]
        if not isinstance(entries, list) or not entries:
            raise ValueError(f"{source}: distractors must be a non-empty list, got {entries!r}")
        distractors = [
            ObjectSpec.from_dict(entry, f"{source}: distractors[{index}]")
            for index, entry in enumerate(entries)
        ]
        names = [object_to_pack.name] + [obj.name for obj in distractors]
        duplicates = sorted({name for name in names if names.count(name) > 1})
        if duplicates:
            raise ValueError(f"{source}: object names must be unique; repeated: {duplicates}")
        return cls(container, object_to_pack, distractors, source)


def default_catalogue_path() -> Path:
    """The packaged catalogue: next to the sources (source tree, editable or symlink install),
    else in the package's ament share directory (a plain colcon install copies it there)."""
    if DEFAULT_CATALOGUE_PATH.exists():
        return DEFAULT_CATALOGUE_PATH
    try:
        from ament_index_python.packages import get_package_share_directory
    except ImportError:
        return DEFAULT_CATALOGUE_PATH
    try:
        share = Path(get_package_share_directory("packitin_core"))
    except LookupError:  # PackageNotFoundError
        return DEFAULT_CATALOGUE_PATH
    return share / "config" / "catalogue.yaml"


def load_catalogue(path: str | Path | None = None) -> Catalogue:
    """Load and validate a catalogue YAML file (default: the packaged config/catalogue.yaml)."""
    path = Path(path) if path is not None else default_catalogue_path()
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as error:
        raise ValueError(f"{path}: not valid YAML: {error}") from error
    return Catalogue.from_dict(data, source=str(path))


# --------------------------------------------------------------------------------------------
# MuJoCo spec building


def add_container(spec: mujoco.MjSpec, container: Container) -> mujoco.MjsBody:
    """Add the container as a static body 'container' (frame = inner floor centre).

    Geoms: container_floor and container_wall_{xneg,xpos,yneg,ypos}, all boxes. The y walls span
    the outer width so that the corners are closed.
    """
    width, length, wall_height = container.size
    thickness = container.wall_thickness
    body = spec.worldbody.add_body(
        name="container", pos=list(container.pos), quat=list(container.quat)
    )
    common = dict(
        type=mujoco.mjtGeom.mjGEOM_BOX,
        friction=[container.friction, TORSIONAL_FRICTION, ROLLING_FRICTION],
        condim=CONTACT_CONDIM,
        rgba=list(container.rgba),
    )
    outer_half_width = 0.5 * width + thickness
    body.add_geom(
        name="container_floor",
        size=[outer_half_width, 0.5 * length + thickness, 0.5 * thickness],
        pos=[0.0, 0.0, -0.5 * thickness],
        **common,
    )
    wall_z = 0.5 * wall_height
    for side, sign in (("xneg", -1.0), ("xpos", 1.0)):
        body.add_geom(
            name=f"container_wall_{side}",
            size=[0.5 * thickness, 0.5 * length, 0.5 * wall_height],
            pos=[sign * (0.5 * width + 0.5 * thickness), 0.0, wall_z],
            **common,
        )
    for side, sign in (("yneg", -1.0), ("ypos", 1.0)):
        body.add_geom(
            name=f"container_wall_{side}",
            size=[outer_half_width, 0.5 * thickness, 0.5 * wall_height],
            pos=[0.0, sign * (0.5 * length + 0.5 * thickness), wall_z],
            **common,
        )
    return body


def add_object(
    spec: mujoco.MjSpec,
    obj: ObjectSpec,
    name: str | None = None,
    pos: Sequence[float] = (0.0, 0.0, 0.0),
    quat: Sequence[float] = (1.0, 0.0, 0.0, 0.0),
    free: bool = True,
    parent: mujoco.MjsBody | None = None,
) -> mujoco.MjsBody:
    """Add an object as a body named `name` (default obj.name) with geom `<name>_geom`.

    free=True gives it a free joint `<name>_joint` (pos/quat then set the initial qpos);
    free=False welds it to `parent` (default the world), e.g. to a suction tool.
    Mass and friction come from the spec; inertia is that of a uniform solid.
    """
    name = name or obj.name
    parent = parent if parent is not None else spec.worldbody
    body = parent.add_body(name=name, pos=list(pos), quat=list(quat))
    if free:
        body.add_freejoint(name=f"{name}_joint")
    geom_type = mujoco.mjtGeom.mjGEOM_BOX if obj.shape == "box" else mujoco.mjtGeom.mjGEOM_CYLINDER
    body.add_geom(
        name=f"{name}_geom",
        type=geom_type,
        size=obj.mujoco_geom_size,
        mass=obj.mass,
        friction=[obj.friction, TORSIONAL_FRICTION, ROLLING_FRICTION],
        condim=CONTACT_CONDIM,
        rgba=list(obj.rgba),
    )
    return body
