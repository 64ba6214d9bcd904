"""Catalogue loading, validation and the MuJoCo bodies it builds. Pure Python, no ROS."""

import copy

import mujoco
import numpy as np
import pytest
import yaml

from packitin_core.catalogue import (
    DEFAULT_CATALOGUE_PATH,
    Catalogue,
    ObjectSpec,
    add_container,
    add_object,
    load_catalogue,
)


@pytest.fixture(scope="module")
def catalogue() -> Catalogue:
    return load_catalogue()


@pytest.fixture
def raw_catalogue() -> dict:
    return yaml.safe_load(DEFAULT_CATALOGUE_PATH.read_text())


def write(tmp_path, data) -> str:
    path = tmp_path / "catalogue.yaml"
    path.write_text(data if isinstance(data, str) else yaml.safe_dump(data))
    return path


def test_default_catalogue_has_the_object_to_pack_and_five_distractors(catalogue):
    assert catalogue.object_to_pack.name == "passata"
    assert catalogue.object_to_pack.shape == "box"
    assert len(catalogue.distractors) >= 5
    shapes = {obj.shape for obj in catalogue.distractors}
    assert shapes == {"box", "cylinder"}  # the paper's set: simple boxes and cylinders
    for obj in catalogue.objects:
        assert all(s > 0 for s in obj.size) and obj.mass > 0 and obj.friction > 0
        assert 0.05 < obj.mass < 1.0, f"{obj.name}: not a supermarket item's mass"
        assert max(obj.size_xyz) < 0.25, f"{obj.name}: too big for the container"
    assert len(set(catalogue.names)) == len(catalogue.names)


def test_container_is_reachable_and_consistent(catalogue):
    container = catalogue.container
    width, length, wall_height = container.size
    assert 0 < container.h_max <= wall_height
    assert np.isclose(np.linalg.norm(container.quat), 1.0)
    # Every inner corner within ~0.75 m of the base: a Panda (0.855 m reach) with a 0.1 m tool
    # reaches it from above.
    for sx in (-1, 1):
        for sy in (-1, 1):
            corner = container.container_to_world([sx * width / 2, sy * length / 2, 0.0])
            assert np.linalg.norm(corner[:2]) < 0.75
    # The container stands on the z = 0 plane of the robot base.
    assert np.isclose(container.pos[2] - container.wall_thickness, 0.0)


def test_get_and_helpers(catalogue):
    passata = catalogue.get("passata")
    np.testing.assert_allclose(passata.half_extents, np.array(passata.size) / 2)
    assert passata.height == passata.size[2]
    with pytest.raises(AttributeError, match="only cylinders"):
        _ = passata.radius
    can = catalogue.get("tomato_can")
    assert can.shape == "cylinder"
    assert can.radius == can.size[0] and can.height == can.size[1]
    assert can.size_xyz == (can.radius, can.radius, can.height)
    np.testing.assert_allclose(can.half_extents, [can.radius, can.radius, can.height / 2])
    with pytest.raises(KeyError, match="no object 'cereal'"):
        catalogue.get("cereal")


def test_container_frame_round_trip(catalogue):
    container = catalogue.container
    points = np.random.default_rng(0).normal(size=(10, 3))
    np.testing.assert_allclose(
        container.container_to_world(container.world_to_container(points)), points, atol=1e-12
    )


def test_spec_dict_round_trip(catalogue):
    for obj in catalogue.objects:
        assert ObjectSpec.from_dict(obj.to_dict()) == obj
    assert type(catalogue.container).from_dict(catalogue.container.to_dict()) == catalogue.container


def _edit(raw, where, key, value):
    data = copy.deepcopy(raw)
    entry = data["distractors"][where] if isinstance(where, int) else data[where]
    if value is KeyError:
        del entry[key]
    else:
        entry[key] = value
    return data


@pytest.mark.parametrize(
    "where, key, value, message",
    [
        (0, "shape", "sphere", r"distractors\[0\] 'tomato_can': unknown shape 'sphere'"),
        (0, "size", [0.03, -0.1], r"'tomato_can': size must be a positive"),
        (0, "size", [0.03, 0.1, 0.1], r"'tomato_can': a cylinder size is \[radius, height\]"),
        (3, "size", [0.1, 0.1], r"'tea_box': a box size is full extents \[x, y, z\]"),
        (3, "mass", 0, r"'tea_box': mass must be a positive"),
        (3, "mass", "heavy", r"'tea_box': mass must be a number"),
        (3, "friction", -0.2, r"'tea_box': friction must be a positive"),
        (3, "mass", KeyError, r"distractors\[3\]: missing key\(s\) \['mass'\]"),
        (3, "colour", [1, 0, 0, 1], r"distractors\[3\]: unknown key\(s\) \['colour'\]"),
        (3, "rgba", [2, 0, 0, 1], r"'tea_box': rgba channels must be in \[0, 1\]"),
        ("object_to_pack", "shape", "cone", r"object_to_pack 'passata': unknown shape 'cone'"),
        ("container", "h_max", -0.1, r"container: h_max must be a positive"),
        ("container", "size", [0.3, 0.4], r"container: size must be a list of 3 numbers"),
        ("container", "pose", {"pos": [0, 0, 0], "quat": [0, 0, 0, 0]}, r"non-zero quaternion"),
        ("container", "pose", {"pos": [0, 0, 0]}, r"container.pose: missing key\(s\) \['quat'\]"),
    ],
)
def test_bad_entries_fail_with_a_clear_message(tmp_path, raw_catalogue, where, key, value, message):
    path = write(tmp_path, _edit(raw_catalogue, where, key, value))
    with pytest.raises(ValueError, match=message) as error:
        load_catalogue(path)
    assert str(path) in str(error.value)  # the message names the file too


def test_duplicate_names_and_structure_errors(tmp_path, raw_catalogue):
    data = copy.deepcopy(raw_catalogue)
    data["distractors"][1]["name"] = data["distractors"][0]["name"]
    with pytest.raises(ValueError, match=r"unique; repeated: \['tomato_can'\]"):
        load_catalogue(write(tmp_path, data))
    data = copy.deepcopy(raw_catalogue)
    del data["distractors"]
    with pytest.raises(ValueError, match=r"missing key\(s\) \['distractors'\]"):
        load_catalogue(write(tmp_path, data))
    with pytest.raises(ValueError, match="not valid YAML"):
        load_catalogue(write(tmp_path, "container: [1, 2\n  bad"))
    with pytest.raises(ValueError, match="expected a mapping"):
        load_catalogue(write(tmp_path, "- just\n- a list\n"))


def test_add_container_and_objects_compile(catalogue):
    spec = mujoco.MjSpec()
    add_container(spec, catalogue.container)
    can = catalogue.get("tomato_can")
    box = catalogue.get("tea_box")
    add_object(spec, can, pos=[0.5, 0.0, 0.2])
    add_object(spec, box, "held_box", pos=[0.5, 0.0, 0.5], free=False)
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)

    def geom(name):
        return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)

    for name in ["container_floor"] + [
        f"container_wall_{s}" for s in ("xneg", "xpos", "yneg", "ypos")
    ]:
        assert geom(name) >= 0, name
        assert model.body_weldid[model.geom_bodyid[geom(name)]] == 0  # static
    # The walls' inner faces bound the inner floor exactly.
    width, length, _ = catalogue.container.size
    xpos = data.geom_xpos[geom("container_wall_xpos")] - np.array(catalogue.container.pos)
    assert np.isclose(xpos[0] - model.geom_size[geom("container_wall_xpos")][0], width / 2)
    ypos = data.geom_xpos[geom("container_wall_ypos")] - np.array(catalogue.container.pos)
    assert np.isclose(ypos[1] - model.geom_size[geom("container_wall_ypos")][1], length / 2)

    can_geom = geom("tomato_can_geom")
    assert model.geom_type[can_geom] == mujoco.mjtGeom.mjGEOM_CYLINDER
    np.testing.assert_allclose(model.geom_size[can_geom][:2], [can.radius, can.height / 2])
    assert np.isclose(model.body_mass[model.geom_bodyid[can_geom]], can.mass)
    assert np.isclose(model.geom_friction[can_geom][0], can.friction)
    joint = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "tomato_can_joint")
    assert model.jnt_type[joint] == mujoco.mjtJoint.mjJNT_FREE
    assert model.nq == 7  # only the free object has a joint
    held = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "held_box")
    np.testing.assert_allclose(model.geom_size[geom("held_box_geom")], np.array(box.size) / 2)
    assert model.body_jntnum[held] == 0
