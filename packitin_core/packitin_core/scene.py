"""Packing scenes: what is in the container and where, saved as YAML, built as a MuJoCo spec.

ROS-free. Generated scenes come from packitin_sim.scene_generator; the footprint geometry
(vertices, shadows, free placements, containment) is in packitin_core.footprint.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import yaml

from packitin_core.catalogue import (
    Catalogue,
    Container,
    ObjectSpec,
    add_container,
    add_object,
    load_catalogue,
)
from packitin_core.poses import check_pose

SCENE_FORMAT = "packitin_scene/1"
MAX_SCENE_FILE_BYTES = 1_000_000  # a scene of a hundred objects is about 20 kB
DEFAULT_TIMESTEP = 0.002
# Friction model. With MuJoCo's defaults (pyramidal cones, impratio 1) resting objects creep
# through their friction cones (soft friction): settled scenes drifted 2-18 mm in 2 s, and
# piles kept sliding at 0.006 s steps. Elliptic cones with impratio 10 hold them to a fraction
# of a millimetre at 0.002 s and 0.006 s steps alike.
DEFAULT_CONE = mujoco.mjtCone.mjCONE_ELLIPTIC
DEFAULT_IMPRATIO = 10.0


# --------------------------------------------------------------------------------------------
# Scene data


@dataclass(frozen=True)
class PlacedObject:
    """An object at a pose in the world frame; quat is (w, x, y, z)."""

    name: str
    pos: tuple[float, float, float]
    quat: tuple[float, float, float, float]


@dataclass
class Scene:
    """A container, its contents and the object to pack. Self-contained: it carries the specs."""

    scene_id: str
    seed: int | None  # generator seed; None for a hand-built scene
    container: Container
    object_specs: dict[str, ObjectSpec]  # the object to pack and every placed object, by name
    object_to_pack: str
    placed_objects: list[PlacedObject]
    # Free-form provenance, saved with the scene: the generator's attempt and rejections.
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        names = [placed.name for placed in self.placed_objects]
        if len(set(names)) != len(names):
            raise ValueError(f"scene {self.scene_id}: placed object names repeat: {names}")
        missing = [n for n in [self.object_to_pack, *names] if n not in self.object_specs]
        if missing:
            raise ValueError(f"scene {self.scene_id}: no object spec for {missing}")

    @property
    def object_to_pack_spec(self) -> ObjectSpec:
        return self.object_specs[self.object_to_pack]

    @property
    def object_names(self) -> list[str]:
        """Names of the placed objects, in order."""
        return [placed.name for placed in self.placed_objects]

    def spec(self, name: str) -> ObjectSpec:
        return self.object_specs[name]

    def placed(self, name: str) -> PlacedObject:
        for placed in self.placed_objects:
            if placed.name == name:
                return placed
        raise KeyError(f"scene {self.scene_id}: no placed object {name!r}; has {self.object_names}")

    def to_dict(self) -> dict:
        return {
            "format": SCENE_FORMAT,
            "scene_id": self.scene_id,
            "seed": self.seed,
            "info": _plain(self.info),
            "container": self.container.to_dict(),
            "object_to_pack": self.object_to_pack_spec.to_dict(),
            "objects": [
                {
                    **self.object_specs[placed.name].to_dict(),
                    "pos": [float(p) for p in placed.pos],
                    "quat": [float(q) for q in placed.quat],
                }
                for placed in self.placed_objects
            ],
        }

    @classmethod
    def from_dict(cls, data: Any, source: str = "<memory>") -> Scene:
        if not isinstance(data, dict) or data.get("format") != SCENE_FORMAT:
            raise ValueError(f"{source}: not a scene file (expected format: {SCENE_FORMAT})")
        missing = [key for key in ("scene_id", "container", "object_to_pack") if key not in data]
        if missing:
            raise ValueError(f"{source}: missing key(s) {missing}")
        object_to_pack = ObjectSpec.from_dict(data["object_to_pack"], f"{source}: object_to_pack")
        specs = {object_to_pack.name: object_to_pack}
        placed_objects = []
        objects = data.get("objects") or []
        if not isinstance(objects, list):
            raise ValueError(f"{source}: objects must be a list, got {objects!r}")
        for index, entry in enumerate(objects):
            where = f"{source}: objects[{index}]"
            if not isinstance(entry, dict) or "pos" not in entry or "quat" not in entry:
                raise ValueError(f"{where}: each object needs pos and quat, got {entry!r}")
            pose_keys = ("pos", "quat")
            spec = ObjectSpec.from_dict(
                {k: v for k, v in entry.items() if k not in pose_keys}, where
            )
            specs[spec.name] = spec
            pos, quat = _floats(entry["pos"], 3, where), _floats(entry["quat"], 4, where)
            check_pose(where, pos, quat, tolerance=math.inf)  # as the message path checks it
            placed_objects.append(PlacedObject(spec.name, pos, quat))
        seed = data.get("seed")
        return cls(
            scene_id=str(data["scene_id"]),
            seed=None if seed is None else int(seed),
            container=Container.from_dict(data["container"], f"{source}: container"),
            object_specs=specs,
            object_to_pack=object_to_pack.name,
            placed_objects=placed_objects,
            info=dict(data.get("info") or {}),
        )

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        header = (
            f"# PackItIn scene {self.scene_id}. Poses: world frame, quat (w, x, y, z); metres.\n"
        )
        body = yaml.dump(self.to_dict(), Dumper=_SceneDumper, sort_keys=False, width=100)
        path.write_text(header + body)
        return path

    @classmethod
    def load(cls, path: str | Path, max_bytes: int = MAX_SCENE_FILE_BYTES) -> Scene:
        """Read a scene file; ValueError (nothing read past max_bytes) for anything that is not
        a regular file of at most max_bytes holding a valid scene."""
        path = Path(path)
        if not path.is_file():  # a FIFO or a device would block or never end
            raise ValueError(f"{path}: not a regular file" if path.exists()
                             else f"{path}: no such file")
        with path.open("rb") as stream:
            raw = stream.read(max_bytes + 1)
        if len(raw) > max_bytes:
            raise ValueError(f"{path}: larger than {max_bytes} bytes, not a scene file")
        try:
            data = yaml.safe_load(raw.decode("utf-8"))
        except (UnicodeDecodeError, yaml.YAMLError) as error:
            raise ValueError(f"{path}: not valid YAML: {' '.join(str(error).split())}") from None
        try:
            return cls.from_dict(data, source=str(path))
        except (TypeError, AttributeError) as error:  # a value of the wrong kind somewhere
            raise ValueError(f"{path}: not a valid scene ({error})") from None


class _SceneDumper(yaml.SafeDumper):
    """Writes lists of numbers on one line ([x, y, z]) and everything else in block style."""


def _represent_list(dumper: yaml.SafeDumper, data: list) -> yaml.Node:
    flow = all(isinstance(item, (int, float, str, bool)) for item in data)
    return dumper.represent_sequence("tag:yaml.org,2002:seq", data, flow_style=flow)


_SceneDumper.add_representer(list, _represent_list)


def _plain(value: Any) -> Any:
    """Convert numpy scalars/arrays and tuples to plain YAML-safe Python values."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def _floats(values: Any, length: int, where: str) -> tuple:
    if not isinstance(values, (list, tuple)) or len(values) != length or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
        raise ValueError(f"{where}: expected {length} numbers, got {values!r}")
    return tuple(float(v) for v in values)


# --------------------------------------------------------------------------------------------
# MuJoCo


def build_scene_spec(
    scene: Scene,
    include_objects: bool = True,
    timestep: float = DEFAULT_TIMESTEP,
    include_ground: bool = True,
    cone: mujoco.mjtCone = DEFAULT_CONE,
    impratio: float = DEFAULT_IMPRATIO,
) -> mujoco.MjSpec:
    """A MjSpec with the container and (optionally) the placed objects as free bodies.

    The placed poses become the model's qpos0, so mj_resetData gives the scene. No robot and no
    object to pack: other modules add those. The ground plane 'ground' is the z = 0 plane the
    robot base stands on. cone, impratio: see DEFAULT_CONE.
    """
    spec = mujoco.MjSpec()
    spec.modelname = scene.scene_id
    spec.option.timestep = timestep
    spec.option.cone = cone
    spec.option.impratio = impratio
    if include_ground:
        spec.worldbody.add_geom(
            name="ground",
            type=mujoco.mjtGeom.mjGEOM_PLANE,
            size=[0.0, 0.0, 0.05],
            rgba=[0.8, 0.8, 0.8, 1.0],
        )
    spec.worldbody.add_light(name="top_light", pos=[0.5, 0.0, 2.0], dir=[0.0, 0.0, -1.0],
                             diffuse=[0.45, 0.45, 0.45])
    add_container(spec, scene.container)
    if include_objects:
        for placed in scene.placed_objects:
            add_object(spec, scene.spec(placed.name), placed.name, placed.pos, placed.quat)
    return spec


def object_poses(
    model: mujoco.MjModel, data: mujoco.MjData, names: Iterable[str]
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """World pose (pos, quat wxyz) of each named body, as copies.

    Free bodies are read from qpos (exact after mj_step); other bodies from xpos/xquat, which
    are only as fresh as the last mj_kinematics/mj_forward.
    """
    poses = {}
    for name in names:
        body_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
        if body_id < 0:
            raise KeyError(f"no body named {name!r} in the model")
        joint_id = model.body_jntadr[body_id]
        if joint_id >= 0 and model.jnt_type[joint_id] == mujoco.mjtJoint.mjJNT_FREE:
            adr = model.jnt_qposadr[joint_id]
            poses[name] = (data.qpos[adr : adr + 3].copy(), data.qpos[adr + 3 : adr + 7].copy())
        else:
            poses[name] = (data.xpos[body_id].copy(), data.xquat[body_id].copy())
    return poses


# --------------------------------------------------------------------------------------------
def upright_scene(objects: Sequence[tuple[ObjectSpec, tuple[float, float]]],
                  catalogue: Catalogue | None = None, scene_id: str = "hand_built") -> Scene:
    """A hand-built scene: the catalogue's container and object to pack, with each object
    standing upright (z up) on the floor at world (x, y). For tests and examples."""
    catalogue = catalogue or load_catalogue()
    floor = catalogue.container.pos[2]
    specs = {catalogue.object_to_pack.name: catalogue.object_to_pack}
    placed = []
    for spec, (x, y) in objects:
        specs[spec.name] = spec
        placed.append(PlacedObject(spec.name, (float(x), float(y), floor + 0.5 * spec.height),
                                   (1.0, 0.0, 0.0, 0.0)))
    return Scene(scene_id=scene_id, seed=None, container=catalogue.container, object_specs=specs,
                 object_to_pack=catalogue.object_to_pack.name, placed_objects=placed)
