# Parameters of the MPC node (packitin_mpc). Every one is described by
# `ros2 param describe /mpc <name>`; these are the defaults (the paper's T, dt and stages).
# All are read at start-up (read-only).
mpc:
  ros__parameters:
    horizon: 100                   # T, model steps of the optimised trajectory (0.6 s)
    timestep: 0.006                # s, dt of the MPC's model
    derivative_interval: 20        # finite-difference derivatives every k-th step
    threads: 2                     # derivative and rollout threads
    iterations_per_cycle: 1        # iLQR iterations per published trajectory
    uninformed_physics: false      # the Uninformed Physics baseline: no container objects
    path_blind: true               # INSERTs that follow an insertion path plan without the
                                   # container's objects (the path came from their physics)
    path_feedforward: 0.0          # their plans' efforts add this times the search's push
                                   # along the path (0 = off)
    predict_delay: 0.0             # s: plan from the state predicted for when the plan acts
    joint_margin: 0.0              # rad inside the joint limits that plans are sent (robot: 0.03)
                                   # (real time; 0 = from the measured state, as in lockstep)
    held_mode: suction             # how the tool holds the object (as the hardware's): suction
                                   # can let go, so a stalled INSERT's retries keep INSERT's
                                   # weights; rigid: they take weights.yaml's
                                   # insert_retry_factors (the bringup scripts copy the
                                   # hardware's held_mode here)
    object_state_topic: /estimator/objects  # or /ground_truth/objects (simulation only)
    min_state_advance: 0.0         # s of sim time the state must move on before the next
                                   # cycle, > 0 also waiting for object states of its time
                                   # (and up to 0.25 s for those with its mocap frame);
                                   # 0 = plan continuously (the bringup scripts set 0.0375
                                   # under a lockstep simulator: one plan per 40 ms)
    state_timeout: 0.25            # s: joint state not received for this long (wall), or
                                   # object states this far from the joint state (sim): stale
    weights_file: ""               # per-stage cost weights; empty = config/weights.yaml
    catalogue_file: ""             # container walls (not in /scene); empty = packitin_core's
    joint_names: [panda_joint1, panda_joint2, panda_joint3, panda_joint4, panda_joint5,
                  panda_joint6, panda_joint7]
    thresholds:
      clearance: 0.12              # m, dz of the pre-pack pose above the pack pose
      pre_pack_tolerance: 0.03     # m: PRE-PACK ends this close to the pre-pack pose in x, y and
                                   # at most this above it (lower over the spot counts)
      base_tolerance: 0.015        # m above the pack height that counts as the base (INSERT)
      fine_tune_tolerance: 0.015   # m, 3D distance to the pack pose that ends FINE-TUNE
      # Beyond the paper: the pack pose's yaw must also be reached (G collides at that yaw).
      pre_pack_yaw_tolerance: 0.2  # rad, yaw error (modulo a half turn) that ends PRE-PACK
      stall_time: 1.5              # s of INSERT without getting stall_progress lower: lift
      stall_progress: 0.005        # m   back to the pre-pack pose and insert again
      retry_tolerance: 0.01        # m, x-y distance to the pre-pack pose that ends a retry's PRE-PACK
      max_retries: 3               # per goal; 0 = never retry (the paper)
      path_lag: 0.02               # m: a goal's insertion path waits while the held object
                                   # is further than this from it
    new_placements:                # beyond the paper: a new pose after a stalled INSERT
      max: 0                       # per goal; 0 = keep the goal's pack pose (the paper)
      service: /plan_placement     # asked, asynchronously, from where the objects are now
      strategy: physics_informed   # or random (the Uninformed Pose baseline's)
      timeout: 60.0                # s of wall time for the answer, else the pose is kept
    time_limit: 20.0               # s of sim time when a goal's time_limit is 0 (the paper's)
    continue_to_done: false        # false: succeed and hold at FINE-TUNE (the paper's success)
    log_throttle: 2.0              # s between two warnings of the same kind
