"""A generated scene packed through contact: the MPC against the emulator in lockstep."""

import numpy as np
import pytest

from packitin_core.world import World, WorldOptions
from packitin_mpc.closed_loop import ClosedLoop
from packitin_mpc.controller import MPCOptions, PackingMPC
from packitin_sim.emulator import Emulator
from packitin_sim.scene_generator import generate_scene

# The placement planner's answer for scene 6 (S = 300, M = 30, seed 0), fixed here so that the
# test follows the MPC alone: the padded carton touches the tomato tin and the tea box there,
# which it must get past to the floor.
SEED = 6
PACK = np.array([0.486099777208708, -0.09724283023349302, 0.0625])
PACK_QUAT = np.array([0.7228796458761447, 0.0, 0.0, -0.6909739630246422])
G = ["tomato_can", "tea_box"]


@pytest.mark.slow
def test_a_generated_scene_reaches_the_base_through_contact():
    scene = generate_scene(SEED)
    emulator = Emulator(World(scene, WorldOptions(held_mode="rigid")))
    mpc = PackingMPC(scene, MPCOptions())
    mpc.set_goal(PACK, G, PACK_QUAT)
    loop = ClosedLoop(emulator, mpc)
    result = loop.run(time_limit=20.0, stop_at_fine_tune=True)
    mpc.close()
    assert result.outcome == "success", result
    # The base is reached where the pushed objects leave room, not at the planned x-y exactly
    # (the paper's INSERT): 3.0 cm here; the paper's own means are 2.0 cm in simulation and
    # 5.0 cm on hardware.
    assert result.final_distance < 0.04
    assert mpc.task.inside(mpc.held_position(mpc.full_state(loop.measure())))
