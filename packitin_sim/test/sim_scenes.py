"""Hand-built scenes for the simulator's tests."""

from packitin_core.catalogue import ObjectSpec, load_catalogue
from packitin_core.scene import Scene, upright_scene


def hand_built_scene(objects: list[tuple[ObjectSpec, tuple[float, float]]],
                     scene_id: str = "hand_built") -> Scene:
    """The catalogue's container and object to pack, with objects standing upright at (x, y)."""
    return upright_scene(objects, scene_id=scene_id)


def catalogue_object(name: str) -> ObjectSpec:
    return load_catalogue().get(name)
