"""Scenes: generation, validity, save/load, the MuJoCo spec. Pure Python, no ROS.

Generated scenes are checked independently of the generator's own geometry: containment from
the compiled MuJoCo model's geoms, and "no collision-free placement" with MuJoCo's collision
detection (mj_geomDistance between a probe box of the object to pack and every other geom).
"""

import math

import mujoco
import numpy as np
import pytest

from packitin_core.catalogue import ObjectSpec, load_catalogue
from packitin_core.footprint import find_collision_free_placement, has_collision_free_placement
from packitin_core.scene import PlacedObject, Scene, build_scene_spec, object_poses
from packitin_sim.scene_generator import GeneratorSettings, free_place_flags, generate_scene

SEEDS = (0, 1, 2)
WALLS = [f"container_wall_{side}" for side in ("xneg", "xpos", "yneg", "ypos")]


@pytest.fixture(scope="module")
def catalogue():
    return load_catalogue()


@pytest.fixture(scope="module")
def scenes(catalogue):
    return {seed: generate_scene(seed, catalogue) for seed in SEEDS}


# --------------------------------------------------------------------------------------------
# Independent MuJoCo checks


class PlacementProbe:
    """The object to pack as a mocap box standing on the container floor, measured against
    every wall and object geom with mj_geomDistance."""

    def __init__(self, scene: Scene, shrink: float = 0.0):
        spec = build_scene_spec(scene)
        obj = scene.object_to_pack_spec
        body = spec.worldbody.add_body(name="probe", mocap=True)
        half = np.array(obj.size) / 2 - [shrink, shrink, 0.0]
        body.add_geom(
            name="probe", type=mujoco.mjtGeom.mjGEOM_BOX, size=half, contype=0, conaffinity=0
        )
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        self.scene = scene
        self.height = obj.size[2]

        def geom(name):
            return mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, name)

        self.probe = geom("probe")
        self.others = [geom(name) for name in WALLS + [f"{n}_geom" for n in scene.object_names]]
        assert min(self.others) >= 0

    def clearance(self, x: float, y: float, yaw: float) -> float:
        """Smallest signed distance (m) from the probe at container-frame (x, y, yaw) to any
        wall or object; negative = in collision. The floor is not counted (it stands on it)."""
        container = self.scene.container
        self.data.mocap_pos[0] = container.container_to_world([x, y, self.height / 2])
        quat = np.zeros(4)
        yaw_quat = np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
        mujoco.mju_mulQuat(quat, np.asarray(container.quat, dtype=float), yaw_quat)
        self.data.mocap_quat[0] = quat
        mujoco.mj_kinematics(self.model, self.data)
        return min(
            mujoco.mj_geomDistance(self.model, self.data, self.probe, other, 0.05, None)
            for other in self.others
        )

    def best_clearance(self, rng, samples=3000, starts=15, iterations=80) -> float:
        """The largest clearance found: random samples over the floor, then a random local
        search from the best of them (to find narrow gaps a uniform sample would miss)."""
        width, length = self.scene.container.width, self.scene.container.length
        poses = np.column_stack(
            [
                rng.uniform(-width / 2, width / 2, samples),
                rng.uniform(-length / 2, length / 2, samples),
                rng.uniform(0.0, 2 * np.pi, samples),
            ]
        )
        clearances = np.array([self.clearance(*pose) for pose in poses])
        best = np.argsort(clearances)[-starts:]
        poses, clearances = poses[best], clearances[best]
        for iteration in range(iterations):
            scale = np.array([0.01, 0.01, 0.2]) * (1.0 - iteration / iterations + 0.05)
            trial = poses + rng.normal(size=poses.shape) * scale
            # Keep the centre over the floor: outside the walls nothing collides.
            trial[:, 0] = np.clip(trial[:, 0], -width / 2, width / 2)
            trial[:, 1] = np.clip(trial[:, 1], -length / 2, length / 2)
            trial_clearances = np.array([self.clearance(*pose) for pose in trial])
            better = trial_clearances > clearances
            poses[better], clearances[better] = trial[better], trial_clearances[better]
        return float(clearances.max())


def mujoco_containment_problems(scene: Scene) -> list[str]:
    """Containment from the compiled model: points on every object geom's surface (box corners,
    cylinder rims) in the container frame must lie inside the walls and below the rim."""
    model = build_scene_spec(scene).compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    container = scene.container
    tolerance = 0.003
    problems = []
    for name in scene.object_names:
        geom = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"{name}_geom")
        size = model.geom_size[geom]
        if model.geom_type[geom] == mujoco.mjtGeom.mjGEOM_BOX:
            signs = np.array([[a, b, c] for a in (-1, 1) for b in (-1, 1) for c in (-1, 1)])
            local = signs * size
        else:
            angles = np.linspace(0, 2 * np.pi, 180, endpoint=False)
            ring = np.column_stack([size[0] * np.cos(angles), size[0] * np.sin(angles)])
            local = np.vstack(
                [np.column_stack([ring, np.full(180, z)]) for z in (-size[1], size[1])]
            )
        world = local @ data.geom_xmat[geom].reshape(3, 3).T + data.geom_xpos[geom]
        points = container.world_to_container(world)
        centre = container.world_to_container(data.geom_xpos[geom])
        if np.any(np.abs(points[:, 0]) > container.width / 2 + tolerance):
            problems.append(f"{name} outside in x")
        if np.any(np.abs(points[:, 1]) > container.length / 2 + tolerance):
            problems.append(f"{name} outside in y")
        if points[:, 2].min() < -tolerance:
            problems.append(f"{name} below the floor")
        if points[:, 2].max() > container.wall_height + tolerance:
            problems.append(f"{name} above the rim")
        if centre[2] >= container.h_max:
            problems.append(f"{name} centre not below h_max")
    ground = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "ground")
    for contact in data.contact[: data.ncon]:
        if ground in (contact.geom1, contact.geom2):
            problems.append("an object touches the ground outside the container")
    return problems


# --------------------------------------------------------------------------------------------
# Generated scenes


def test_same_seed_gives_the_same_scene(scenes, catalogue):
    again = generate_scene(SEEDS[0], catalogue)
    assert again.object_names == scenes[SEEDS[0]].object_names
    for a, b in zip(again.placed_objects, scenes[SEEDS[0]].placed_objects, strict=True):
        np.testing.assert_allclose(a.pos, b.pos, atol=1e-9, rtol=0)
        np.testing.assert_allclose(a.quat, b.quat, atol=1e-9, rtol=0)


def test_different_seeds_give_different_scenes(scenes):
    first, second = scenes[SEEDS[0]], scenes[SEEDS[1]]
    assert first.scene_id != second.scene_id
    distance = max(
        np.linalg.norm(np.subtract(first.placed(name).pos, second.placed(name).pos))
        for name in first.object_names
    )
    assert distance > 0.01


@pytest.mark.parametrize("seed", SEEDS)
def test_generated_scene_has_all_distractors_inside(scenes, catalogue, seed):
    scene = scenes[seed]
    assert scene.seed == seed
    assert scene.object_names == [obj.name for obj in catalogue.distractors[:5]]
    assert scene.object_to_pack == catalogue.object_to_pack.name
    assert mujoco_containment_problems(scene) == []


@pytest.mark.parametrize("seed", SEEDS)
def test_generated_scene_has_reduced_free_space_by_mujoco(scenes, seed):
    """Default scenes: the object to pack fits somewhere, but nowhere with free_clearance of
    room (MuJoCo's distances, an independent search)."""
    probe = PlacementProbe(scenes[seed])
    best = probe.best_clearance(np.random.default_rng(seed))
    limit = GeneratorSettings().free_clearance
    assert best < limit, f"seed {seed}: MuJoCo found a placement with clearance {best:.4f} m"
    # The generator's lattice found a free placement; the local search gets within a
    # millimetre of it (it cannot be exact: such gaps are as narrow as the lattice allows).
    assert has_collision_free_placement(scenes[seed], certify=False)
    assert best > -0.001, f"seed {seed}: best clearance found {best:.4f} m"


def test_full_scene_has_no_collision_free_placement_by_mujoco(catalogue):
    scene = generate_scene(SEEDS[0], catalogue, settings=GeneratorSettings(free_space="none"))
    assert scene.info["free_space"] == "none"
    best = PlacementProbe(scene).best_clearance(np.random.default_rng(0))
    assert best < 0.0, f"MuJoCo found a placement with clearance {best:.4f} m"


def test_generator_settings_reject_unknown_free_space():
    with pytest.raises(ValueError, match="free_space"):
        GeneratorSettings(free_space="roomy")
    with pytest.raises(ValueError, match="free_clearance"):
        GeneratorSettings(free_clearance=0.0)
    with pytest.raises(ValueError, match="tool_radius"):
        GeneratorSettings(tool_radius=-0.01)


@pytest.mark.parametrize("timestep", [0.002, 0.006])
def test_generated_scene_stays_at_rest(scenes, timestep):
    for scene in scenes.values():
        model = build_scene_spec(scene, timestep=timestep).compile()
        data = mujoco.MjData(model)
        start = object_poses(model, data, scene.object_names)
        for _ in range(int(round(1.0 / timestep))):
            mujoco.mj_step(model, data)
        end = object_poses(model, data, scene.object_names)
        for name in scene.object_names:
            moved = np.linalg.norm(end[name][0] - start[name][0])
            assert moved < 0.003, f"{scene.scene_id}: {name} moved {moved * 1000:.1f} mm"


def test_generator_rejects_bad_arguments(catalogue):
    with pytest.raises(ValueError, match="n_objects must be in 1..6"):
        generate_scene(0, catalogue, n_objects=7)
    with pytest.raises(ValueError, match="non-negative integer"):
        generate_scene(-1, catalogue)


# --------------------------------------------------------------------------------------------
# Save / load and the MuJoCo spec


def test_save_load_round_trip(scenes, tmp_path):
    scene = scenes[SEEDS[0]]
    path = scene.save(tmp_path / "scene.yaml")
    text = path.read_text()
    assert "tomato_can" in text and "pos: [" in text  # human-readable, one line per vector
    loaded = Scene.load(path)
    assert loaded == scene
    assert loaded.object_specs == scene.object_specs  # self-contained: specs travel with it
    assert build_scene_spec(loaded).to_xml() == build_scene_spec(scene).to_xml()
    model_a, model_b = build_scene_spec(scene).compile(), build_scene_spec(loaded).compile()
    for field in ("qpos0", "body_pos", "body_quat", "body_mass", "geom_size", "geom_friction"):
        np.testing.assert_array_equal(getattr(model_a, field), getattr(model_b, field))


def test_load_rejects_other_files(tmp_path):
    path = tmp_path / "not_a_scene.yaml"
    path.write_text("container: {}\n")
    with pytest.raises(ValueError, match="not a scene file"):
        Scene.load(path)
    path.write_text("format: packitin_scene/1\nscene_id: x\n")
    with pytest.raises(ValueError, match=r"missing key\(s\) \['container', 'object_to_pack'\]"):
        Scene.load(path)


def test_build_scene_spec_options(scenes):
    scene = scenes[SEEDS[0]]
    model = build_scene_spec(scene, timestep=0.006).compile()
    assert model.opt.timestep == 0.006
    assert model.nq == 7 * len(scene.object_names)
    data = mujoco.MjData(model)
    poses = object_poses(model, data, scene.object_names)
    for placed in scene.placed_objects:  # the scene is the model's initial state
        np.testing.assert_allclose(poses[placed.name][0], placed.pos)
        np.testing.assert_allclose(poses[placed.name][1], placed.quat)
    empty = build_scene_spec(scene, include_objects=False).compile()
    assert empty.nq == 0 and empty.nbody == 2  # world and the container
    with pytest.raises(KeyError, match="no body named 'cereal'"):
        object_poses(model, data, ["cereal"])


# --------------------------------------------------------------------------------------------
# has_collision_free_placement on hand-built scenes


def hand_built(catalogue, objects: list[tuple[ObjectSpec, tuple, float]]) -> Scene:
    """A scene of objects lying flat, given as (spec, container-frame xy, yaw)."""
    container = catalogue.container
    placed = []
    for spec, (x, y), yaw in objects:
        pos = container.container_to_world([x, y, spec.half_extents[2]])
        quat = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
        placed.append(PlacedObject(spec.name, tuple(float(p) for p in pos), quat))
    specs = {spec.name: spec for spec, _, _ in objects}
    specs[catalogue.object_to_pack.name] = catalogue.object_to_pack
    return Scene("hand_built", None, container, specs, catalogue.object_to_pack.name, placed)


def test_sparse_scene_has_a_free_placement(catalogue):
    width, length = catalogue.container.width, catalogue.container.length
    can = catalogue.get("tomato_can")
    scene = hand_built(catalogue, [(can, (-width / 2 + can.radius, -length / 2 + can.radius), 0.0)])
    assert has_collision_free_placement(scene)
    assert has_collision_free_placement(scene, certify=False)
    # Room all round: 3 cm fits beside one can in the corner; half the floor's width does not.
    assert has_collision_free_placement(scene, certify=False, clearance=0.03)
    assert not has_collision_free_placement(scene, certify=False, clearance=0.5 * width)
    placement = find_collision_free_placement(scene)
    assert placement is not None and placement.name == scene.object_to_pack
    probe = PlacementProbe(scene)
    local = scene.container.world_to_container(np.array(placement.pos))
    yaw = 2 * math.atan2(placement.quat[3], placement.quat[0])
    assert probe.clearance(local[0], local[1], yaw) > -1e-6  # MuJoCo agrees: no collision


def slab(name, x_size, y_size):
    return ObjectSpec(name, "box", (x_size, y_size, 0.05), 0.3, 0.4)


def test_packed_scene_has_no_free_placement(catalogue):
    # Four slabs tile the floor with 1 cm gaps: nothing 63 x 90 mm fits anywhere.
    width, length = catalogue.container.width, catalogue.container.length
    sx, sy = width / 2 - 0.01, length / 2 - 0.01
    objects = [
        (slab(f"slab_{i}", sx, sy), (cx * (sx / 2 + 0.005), cy * (sy / 2 + 0.005)), 0.0)
        for i, (cx, cy) in enumerate([(-1, -1), (-1, 1), (1, -1), (1, 1)])
    ]
    scene = hand_built(catalogue, objects)
    assert not has_collision_free_placement(scene)
    assert find_collision_free_placement(scene) is None
    assert PlacementProbe(scene).best_clearance(np.random.default_rng(0), 1000, 5, 30) < 0.0


@pytest.mark.parametrize("gap, fits", [(0.050, False), (0.075, True)])
def test_a_slot_fits_only_when_wide_enough(catalogue, gap, fits):
    # Two slabs across the container leave a slot `gap` wide along x, the full length in y.
    width = catalogue.container.width
    slab_width = (width - gap) / 2
    length = catalogue.container.length
    objects = [
        (slab("left", slab_width, length), (-(gap + slab_width) / 2, 0.0), 0.0),
        (slab("right", slab_width, length), ((gap + slab_width) / 2, 0.0), 0.0),
    ]
    scene = hand_built(catalogue, objects)
    assert has_collision_free_placement(scene) is fits
    best = PlacementProbe(scene).best_clearance(np.random.default_rng(1), 1000, 5, 40)
    assert (best >= -1e-6) is fits


def test_a_slot_flush_against_a_wall_is_out_of_the_tools_reach(catalogue):
    # One slab fills the floor but for a 70 mm slot along the x- wall: the 63 mm carton fits
    # there, but its centre would be 35 mm from the wall, inside the pump housing's radius.
    width, length = catalogue.container.width, catalogue.container.length
    gap = 0.070
    objects = [(slab("rest", width - gap, length), (gap / 2, 0.0), 0.0)]
    scene = hand_built(catalogue, objects)
    tool = GeneratorSettings().tool_radius
    assert has_collision_free_placement(scene, certify=False)
    assert not has_collision_free_placement(scene, certify=False, tool_radius=tool)
    # The same slot in the middle of the floor is within reach.
    halves = (width - gap) / 2
    middle = [(slab("left", halves, length), (-(gap + halves) / 2, 0.0), 0.0),
              (slab("right", halves, length), ((gap + halves) / 2, 0.0), 0.0)]
    assert has_collision_free_placement(hand_built(catalogue, middle), certify=False,
                                        tool_radius=tool)


def test_reachable_scenes_have_a_free_placement_the_tool_reaches(catalogue):
    settings = GeneratorSettings(free_space="reachable")
    scene = generate_scene(SEEDS[0], catalogue, settings=settings)
    assert scene.info["free_space"] == "reachable"
    assert has_collision_free_placement(scene, certify=False, tool_radius=settings.tool_radius)
    assert not has_collision_free_placement(scene, certify=False,
                                            clearance=settings.free_clearance)


FREE_SPACE_REASONS = {"free placement", "no free placement", "no reachable free placement", "roomy"}


def test_any_keeps_each_seeds_first_settled_fill(catalogue, scenes):
    for seed in SEEDS:
        scene = generate_scene(seed, catalogue, settings=GeneratorSettings(free_space="any"))
        assert scene.info["free_space"] == "any"
        # Only physics (not at rest, not inside) rejects a fill: none for the room it leaves.
        assert not set(scene.info["rejected_attempts"]) & FREE_SPACE_REASONS, scene.info
        assert scene.info["attempt"] == sum(scene.info["rejected_attempts"].values())
        # The same fill as the first attempt of a filtered kind that settled, when that
        # attempt was accepted by the filter too.
        reduced = scenes[seed]
        assert scene.info["attempt"] <= reduced.info["attempt"]
        if scene.info["attempt"] == reduced.info["attempt"]:
            assert scene.placed_objects == reduced.placed_objects


def test_free_place_flags_say_what_room_a_scene_leaves(catalogue):
    full = generate_scene(SEEDS[0], catalogue, settings=GeneratorSettings(free_space="none"))
    assert free_place_flags(full) == {"collision_free": False, "reachable": False}
    snug = generate_scene(SEEDS[0], catalogue, settings=GeneratorSettings(free_space="reachable"))
    assert free_place_flags(snug) == {"collision_free": True, "reachable": True}


def test_objects_above_the_carton_height_do_not_block(catalogue):
    # A slab covering the whole floor but lifted above the carton's top does not block it.
    container = catalogue.container
    cover = ObjectSpec("shelf", "box", (container.width, container.length, 0.01), 0.3, 0.4)
    height = catalogue.object_to_pack.height
    pos = container.container_to_world([0.0, 0.0, height + 0.01])
    scene = Scene(
        "lifted",
        None,
        container,
        {"shelf": cover, catalogue.object_to_pack.name: catalogue.object_to_pack},
        catalogue.object_to_pack.name,
        [PlacedObject("shelf", tuple(pos), (1.0, 0.0, 0.0, 0.0))],
    )
    assert has_collision_free_placement(scene)
    lowered = Scene(
        "lowered",
        None,
        container,
        scene.object_specs,
        scene.object_to_pack,
        [PlacedObject("shelf", tuple(pos - [0, 0, 0.015]), (1.0, 0.0, 0.0, 0.0))],
    )
    assert not has_collision_free_placement(lowered)
