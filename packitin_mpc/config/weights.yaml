# Residual weights per task stage: the paper's Table of weight modifiers (w running, w_f
# terminal), read by packitin_mpc.costs.load_weights. Each residual r enters the cost as
# w * 0.5 * (r / scale)^2 summed over its components; `scale` gives residuals of different
# units comparable magnitudes (scale 1 = the paper's raw units).
#
# Residuals (see the paper's "Residuals"):
#   pos_x, pos_y, pos_z  held object position minus the stage's target (m)
#   upright              x and y of the held object's z axis (sin of its tilt; 0 when upright)
#   yaw                  the held object's yaw error (rad) to the pack pose's heading, or to its
#                        opposite (the box looks the same), chosen once per goal; not in the
#                        paper (optional, default 0): see below
#   ee_force             force on the tool tip, held object's weight removed (N), 3 components
#   rjl                  cosh(q - joint midpoint) - 1 per joint
#   rjv                  joint velocity per joint (rad/s); a list gives per-joint weights
#   velocity_limit       how far each joint's velocity is beyond 0.8 of the Panda's limit
#                        (rad/s, a hinge; costs.VELOCITY_LIMIT_FRACTION); not in the paper
#                        (optional, default 0): see below
#   obstacle_repulsion   exp(-xy distance of each object in G to the target), weight decaying
#                        linearly to 0 over or_decay_steps MPC steps from the start of INSERT
#   wall_clearance       how far the tool's pump housing (both ends of its cylinder) is inside
#                        `margin` (3 mm) of a container wall's inner face, once its bottom is
#                        within 2 cm above the walls' top (m, saturating at 5 mm; 4 components);
#                        not in the paper (optional, default 0): see below
#   approach_height      the first PRE-PACK only: how far the held object's centre is below the
#                        height that has its bottom 1 cm above the walls' top, while it is more
#                        than 5 mm (fully from 15 mm) off the pre-pack pose sideways (m); not
#                        in the paper (optional, default 0): see below
#   path                 INSERT with an insertion path only (packitin_mpc.task.InsertionPath):
#                        the held object's centre (m, 3) and its z axis' x, y (2) less the
#                        path's at each step; not in the paper (optional, default 0)
#   control              joint torque (Nm): not in the paper; a small weight keeps the
#                        iLQR's control Hessian well conditioned
#
# insert_retry_factors (not in the paper): after an INSERT stalled k times (it lifts back and
# tries again, thresholds.max_retries), INSERT's weight of each listed residual is multiplied by
# factor ** k; factors in [0, 1]. See below.
scales:
  pos: 1.0
  upright: 1.0
  yaw: 1.0
  ee_force: 10.0
  rjl: 1.0
  rjv: 1.0
  velocity_limit: 0.5
  obstacle_repulsion: 1.0
  wall_clearance: 0.001
  approach_height: 0.01
  path: 1.0
  control: 10.0
or_decay_steps: 800          # Z: 800 x 6 ms = 4.8 s
# Deviations from the paper's Table, measured in closed loop against the emulator:
# - rjl running weight 0.01 instead of 0.1: with quadratic norms over 100 steps, 0.1 held the
#   carton 3-4 cm short of the pre-pack pose (joint 7 starts 0.8 rad from its midpoint);
# - FINE_TUNE rjv 0.02 / 1.0 instead of 0: without any velocity cost the wrist spun freely.
# - yaw, added: the planner's pose has a yaw and G is what collides at that yaw, but the paper's
#   residuals leave the held object's yaw free; on generated scenes the carton arrived at the
#   HOME yaw, up to 90 degrees off (a 63 x 90 mm footprint turned), onto other objects.
# - wall_clearance, added (weight 1 in every stage; the room the planner leaves the housing,
#   `tool_radius`, is 4 mm, so a pack pose itself costs nothing): with the suction pump and the
#   40 N stop (`mpc_trials.py --seeds 0-47 --held-mode suction --force-limit 40`) 22 of 48
#   packed against 18, force stops 7 against 16 (the housing on a rim at up to 233 N), more
#   suction releases (11 against 5); in `ideal` 31 of seeds 0-39 against 32. Its weight at
#   0.1 left housings 1-2 mm from the wall and on the rim; an ee_force weight of 1 in PRE_PACK
#   besides (a retry lifts among the objects and walls) packed 26 of 40 in `ideal`: not kept.
# - approach_height, added (weight 1 in PRE_PACK, the first PRE-PACK only; scale 1 cm): the
#   pre-pack pose has the carton's bottom below the walls' top, and a carton that came down 2-3
#   cm beside it rested on a wall's rim (or a tall neighbour) until the time ran out.
# - velocity_limit, added (weight 1 in PRE_PACK, scale 0.5 rad/s): the first plans of a large
#   yaw turn spun joint 7 at up to 7 rad/s (the Panda's limit is 2.61). With each plan reaching
#   the robot 0.07-0.15 s after its state (the graph in real time on a loaded machine), the
#   robot jumped that far into plans made for where it had been and the arm was thrown about
#   (4x the velocity limits, torques at their limits, the carton 0.7 m off; the graph's fault
#   tests with the planner's fallback answer of seed 4). At scale 0.25 the hinge was too stiff
#   for one iteration a cycle (the same turn went unstable again at 0.1 s); in INSERT (weight 1
#   there too) the ROS-free loop lost 3 more of seeds 0-22, so it is off in INSERT and FINE_TUNE.
# Measured and kept at the paper's value: INSERT ee_force 0.1 / 0.1 instead of 1 / 1 packed 76
# of seeds 0-99 in the ROS-free loop against 74 (and reached the base sooner), but through the
# graph the same 26 of seeds 0-39 (docs/experiments.md) at twice the mean EE force.
# - insert_retry_factors ee_force 0, added: every failure of the ROS-free loop on the 100
#   reachable scenes (`mpc_trials.py --scenes 100 --plan-seed scene --plan-from settled
#   --free-space reachable`, 88 packed) had stalled its INSERT 3 times at 8-70 N of EE force,
#   held back by that cost, and Uninformed Physics (no objects, so no force to pay) packed 6 of
#   the graph's 12 failures with the same pack poses. On the 44 scenes with a retry, factor 1
#   (the paper's weights on every try) packed 32, 0.1 packed 36, 0 packed 38 and lost none of
#   the 32. A first INSERT is the paper's; only a goal that stalled pushes without the cost,
#   and only with a rigid hold (the MPC's held_mode): a suction cup let go under it.
insert_retry_factors:
  ee_force: 0.0
stages:
  PRE_PACK:
    pos_x: {w: 2.0, w_f: 100.0}
    pos_y: {w: 2.0, w_f: 100.0}
    pos_z: {w: 0.1, w_f: 50.0}
    upright: {w: 0.1, w_f: 20.0}
    yaw: {w: 1.0, w_f: 20.0}
    ee_force: {w: 0.0, w_f: 0.0}
    rjl: {w: 0.01, w_f: 0.1}
    rjv: {w: 0.02, w_f: 1.0}
    velocity_limit: {w: 1.0, w_f: 1.0}
    obstacle_repulsion: {w: 0.0, w_f: 0.0}
    wall_clearance: {w: 1.0, w_f: 1.0}
    approach_height: {w: 1.0, w_f: 1.0}
    control: {w: 0.001, w_f: 0.0}
  INSERT:
    pos_x: {w: 1.0, w_f: 100.0}
    pos_y: {w: 1.0, w_f: 100.0}
    pos_z: {w: 1.0, w_f: 200.0}
    upright: {w: 0.0, w_f: 0.0}
    yaw: {w: 0.1, w_f: 10.0}
    ee_force: {w: 1.0, w_f: 1.0}
    rjl: {w: 0.01, w_f: 0.1}
    rjv: {w: [0.15, 0.02, 0.15, 0.02, 0.02, 0.02, 0.02], w_f: [0.15, 0.02, 0.15, 0.02, 0.02, 0.02, 0.02]}
    velocity_limit: {w: 0.0, w_f: 0.0}
    obstacle_repulsion: {w: 1.0, w_f: 1.0}
    wall_clearance: {w: 1.0, w_f: 1.0}
    path: {w: [20.0, 20.0, 20.0, 1.0, 1.0], w_f: [200.0, 200.0, 200.0, 10.0, 10.0]}
    control: {w: 0.001, w_f: 0.0}
  FINE_TUNE:
    pos_x: {w: 1.0, w_f: 200.0}
    pos_y: {w: 1.0, w_f: 200.0}
    pos_z: {w: 0.01, w_f: 20.0}
    upright: {w: 0.1, w_f: 20.0}
    yaw: {w: 0.1, w_f: 20.0}
    ee_force: {w: 0.0, w_f: 0.0}
    rjl: {w: 0.01, w_f: 0.1}
    rjv: {w: 0.02, w_f: 1.0}
    velocity_limit: {w: 0.0, w_f: 0.0}
    obstacle_repulsion: {w: 0.0, w_f: 0.0}
    wall_clearance: {w: 1.0, w_f: 1.0}
    control: {w: 0.001, w_f: 0.0}
