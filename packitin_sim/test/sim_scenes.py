"""Hand-built scenes for the simulator's tests."""

from packitin_sim.catalogue import ObjectSpec, load_catalogue
from packitin_sim.scene import PlacedObject, Scene


def hand_built_scene(objects: list[tuple[ObjectSpec, tuple[float, float]]],
                     scene_id: str = "hand_built") -> Scene:
    """The catalogue's container and object to pack, with objects standing upright at (x, y)."""
    catalogue = load_catalogue()
    floor = catalogue.container.pos[2]
    specs = {catalogue.object_to_pack.name: catalogue.object_to_pack}
    placed = []
    for spec, (x, y) in objects:
        specs[spec.name] = spec
        placed.append(PlacedObject(spec.name, (x, y, floor + 0.5 * spec.height), (1, 0, 0, 0)))
    return Scene(scene_id=scene_id, seed=None, container=catalogue.container, object_specs=specs,
                 object_to_pack=catalogue.object_to_pack.name, placed_objects=placed)


def catalogue_object(name: str) -> ObjectSpec:
    return load_catalogue().get(name)
