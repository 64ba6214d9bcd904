"""The wall-clearance residual: the tool's housing keeps off the container's walls and rims."""

import mujoco
import numpy as np

from packitin_core import panda
from packitin_core.scene import upright_scene
from packitin_core.world import World, WorldOptions
from packitin_mpc.closed_loop import ClosedLoop
from packitin_mpc.controller import MPCOptions, PackingMPC
from packitin_mpc.costs import DEFAULT_WEIGHTS, WallClearance, load_weights
from packitin_mpc.ilqr import wall_clearance
from packitin_sim.emulator import Emulator

UP = np.array([0.0, 0.0, 1.0])


def walls() -> WallClearance:
    # A container turned 30 degrees about z, so that the frame change is exercised.
    c, s = np.cos(np.radians(30.0)), np.sin(np.radians(30.0))
    rotation = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return WallClearance(centre=np.array([0.5, 0.1, 0.01]), rotation=rotation,
                         half_extent=np.array([0.115, 0.135]), wall_height=0.15,
                         housing_radius=0.04, housing_offset=0.0775, housing_length=0.075)


def held_at(w: WallClearance, local_bottom: np.ndarray, zaxis: np.ndarray = UP) -> np.ndarray:
    """The held object's centre that puts the housing's bottom at a container-frame point."""
    return w.centre + w.rotation @ local_bottom - w.housing_offset * zaxis


def test_the_residual_is_zero_with_room_and_above_the_rim_and_grows_towards_a_wall():
    w = walls()
    x_touch = w.half_extent[0] - w.housing_radius  # the housing's side on the +x wall
    points = np.array([
        [0.0, 0.0, 0.05],                        # centre, low
        [x_touch - 2 * w.margin, 0.0, 0.05],     # beyond the margin from the wall
        [x_touch + 0.01, 0.0, 0.2],              # over the rim, far above it
        [x_touch - 0.5 * w.margin, 0.0, 0.05],   # inside the margin
        [x_touch, 0.0, 0.05],                    # touching
        [x_touch, 0.0, w.wall_height + 0.5 * w.band],  # touching, half faded in
        [0.0, -(w.half_extent[1] - w.housing_radius), 0.05],  # touching the -y wall
    ])
    r = w.residual(np.array([held_at(w, p) for p in points]), np.tile(UP, (len(points), 1)))
    hinge = lambda depth: w.saturation * np.tanh(np.asarray(depth) / w.saturation)
    assert np.all(r[:3] == 0.0)
    for end in (0, 2):  # upright: both ends of the housing alike
        assert np.allclose(r[3:6, end], [hinge(0.5 * w.margin), hinge(w.margin),
                                         0.5 * hinge(w.margin)])
        assert np.allclose(r[3:6, end + 1], 0.0)
        assert np.allclose(r[6, end:end + 2], [0.0, hinge(w.margin)])
    # Far over the rim, low: the residual saturates.
    far = w.residual(held_at(w, np.array([x_touch + 0.05, 0.0, 0.05]))[None], UP[None])
    assert w.saturation * 0.99 < far[0, 0] <= w.saturation
    # Leaning towards the wall: the bottom has room, the top end does not.
    lean = np.radians(5.0)
    zaxis = w.rotation @ np.array([np.sin(lean), 0.0, np.cos(lean)])
    bottom = np.array([x_touch - 2 * w.margin, 0.0, 0.05])
    r = w.residual(held_at(w, bottom, zaxis)[None], zaxis[None])[0]
    overhang = w.housing_length * np.sin(lean) - 2 * w.margin
    assert r[0] == 0.0 and np.isclose(r[2], hinge(w.margin + overhang))


def test_the_residual_jacobians_match_finite_differences():
    w = walls()
    rng = np.random.default_rng(5)
    x_touch = w.half_extent[0] - w.housing_radius
    for _ in range(20):
        local = np.array([x_touch + rng.uniform(-0.004, 0.002), rng.uniform(-0.09, 0.09),
                          w.wall_height + rng.uniform(-0.01, 0.025)])
        zaxis = UP + rng.normal(0.0, 0.05, 3)
        zaxis /= np.linalg.norm(zaxis)
        pos = held_at(w, local, zaxis)
        r, d_pos, d_z = w.residual_and_jacobians(pos[None], zaxis[None])
        assert np.array_equal(r, w.residual(pos[None], zaxis[None]))
        eps = 1e-7
        for k in range(3):
            step = eps * np.eye(3)[k]
            numeric_pos = (w.residual((pos + step)[None], zaxis[None]) - r)[0] / eps
            numeric_z = (w.residual(pos[None], (zaxis + step)[None]) - r)[0] / eps
            assert np.allclose(numeric_pos, d_pos[0, :, k], atol=1e-5)
            assert np.allclose(numeric_z, d_z[0, :, k], atol=1e-5)


def test_the_optimisers_walls_are_its_containers_and_its_tools():
    scene = upright_scene([])
    w = wall_clearance(World(scene, WorldOptions(held_mode="rigid", task_sensors=True)))
    assert np.allclose(w.half_extent, 0.5 * np.array(scene.container.size[:2]))
    assert np.isclose(w.wall_height, scene.container.wall_height)
    assert w.housing_radius == panda.PUMP_HOUSING_RADIUS
    assert np.isclose(w.housing_offset, 0.5 * scene.object_to_pack_spec.height
                      + panda.PUMP_NOZZLE_LENGTH)
    assert w.housing_length == panda.PUMP_HOUSING_LENGTH


def test_weights_without_a_wall_clearance_entry_give_it_no_weight(tmp_path):
    assert load_weights().stages["INSERT"].running["wall_clearance"].all()  # the packaged file's
    lines = [ln for ln in DEFAULT_WEIGHTS.read_text().splitlines()
             if not ln.strip().startswith("wall_clearance:")]
    path = tmp_path / "weights.yaml"
    path.write_text("\n".join(lines) + "\n")
    weights = load_weights(path)
    assert all(not weights.stages[s].running["wall_clearance"].any()
               and not weights.stages[s].terminal["wall_clearance"].any()
               for s in weights.stages)


def test_the_mpc_lowers_the_carton_beside_a_wall_without_landing_the_housing_on_its_rim():
    """A pack pose whose housing would overlap the +x wall by 4.5 mm (the carton 4 mm from it):
    the MPC stops the housing short of the wall and reaches the floor; without the residual
    (weights with wall_clearance 0) the housing lands on the rim (300 N) and slides past."""
    scene = upright_scene([])
    container = scene.container
    emulator = Emulator(World(scene, WorldOptions(held_mode="rigid")))
    mpc = PackingMPC(scene, MPCOptions())
    inner_x = container.pos[0] + 0.5 * container.width
    half = 0.5 * np.array(scene.object_to_pack_spec.size)
    pack = np.array([inner_x - half[0] - 0.004, 0.0, container.pos[2] + half[2]])
    mpc.set_goal(pack, [], np.array([1.0, 0.0, 0.0, 0.0]))
    world = emulator.world
    housing = mujoco.mj_name2id(world.model, mujoco.mjtObj.mjOBJ_GEOM, "pump_housing")
    walls = {mujoco.mj_name2id(world.model, mujoco.mjtObj.mjOBJ_GEOM, f"container_wall_{s}")
             for s in ("xneg", "xpos", "yneg", "ypos")}
    touches = []

    def on_cycle(plan, e):
        d = e.data
        touches.extend(i for i in range(d.ncon)
                       if {int(d.contact.geom1[i]), int(d.contact.geom2[i])} & walls
                       and housing in (int(d.contact.geom1[i]), int(d.contact.geom2[i])))

    result = ClosedLoop(emulator, mpc).run(time_limit=10.0, stop_at_fine_tune=True,
                                           on_cycle=on_cycle)
    assert result.outcome == "success", result
    assert not touches
    tip_x = world.data.site_xpos[world.tip_site][0]
    assert tip_x + panda.PUMP_HOUSING_RADIUS < inner_x
