"""World options that shape the compiled model."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from packitin_core.world import World, WorldOptions, nominal_options
from packitin_sim.scene_generator import generate_scene


@pytest.fixture(scope="module")
def scene():
    return generate_scene(0)


def test_contact_condim_caps_every_contact_and_zero_keeps_the_catalogues(scene):
    catalogue = World(scene, nominal_options(object_joints="slide"))
    capped = World(scene, nominal_options(object_joints="slide", contact_condim=3))
    assert catalogue.model.geom_condim.max() == 4  # the objects' torsional friction
    assert capped.model.geom_condim.max() == 3
    np.testing.assert_array_equal(capped.model.geom_condim,
                                  np.minimum(catalogue.model.geom_condim, 3))
    for world in (catalogue, capped):  # and the contacts of a resting scene have them
        mujoco.mj_forward(world.model, world.data)
        dims = {int(c.dim) for c in world.data.contact[:world.data.ncon]}
        assert dims and max(dims) == world.model.geom_condim.max()


@pytest.mark.parametrize("condim", [2, 5, 7, -1])
def test_a_contact_condim_mujoco_has_not_is_refused(scene, condim):
    with pytest.raises(ValueError, match="contact_condim must be"):
        World(scene, WorldOptions(contact_condim=condim))
