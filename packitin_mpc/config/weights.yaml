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
# Deviations from the paper's Table, each with its reason and measurement in docs/design.md
# (#deviations) and docs/experiments.md:
# - rjl running 0.01 (not 0.1): 0.1 held the carton 3-4 cm short of the pre-pack pose;
# - FINE_TUNE rjv 0.02 / 1.0 (not 0): without a velocity cost the wrist spun freely;
# - yaw, added: G is what collides at the planner's yaw, and the carton arrived at HOME's;
# - wall_clearance, added (1 everywhere): the suction housing on a wall's rim was force-stopped;
# - approach_height, added (1 in the first PRE-PACK): a carton beside the spot rested on a rim;
# - velocity_limit, added (1 in PRE-PACK only): late plans of a yaw turn threw the arm about;
# - INSERT path, added: goals with an insertion path follow it;
# - insert_retry_factors ee_force 0, added: a stalled rigid-hold goal retries without the force
#   cost (a suction cup let go under it; held_mode rigid only).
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
