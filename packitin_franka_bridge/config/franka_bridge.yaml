# Parameters of the franka bridge (packitin_franka_bridge) for a real Panda under franka_ros2,
# a Cobot-Pump-like vacuum tool behind a Trigger-service adapter and OptiTrack through
# natnet_ros2. Every one is described by `ros2 param describe /franka_bridge <name>`.
# Try it first with dry_run: true (the default here): nothing is sent to the robot or the pump.
franka_bridge:
  ros__parameters:
    dry_run: true                  # log what would be sent; set false only after a dry run
    joint_prefix: panda_           # franka's joint names: panda_joint1..7; fr3_ on an FR3
    franka:                        # franka_ros2's topics (relative: `-r __ns:=/<ns>` follows
                                   # a namespaced franka_ros2)
      joint_states: franka/joint_states
      external_wrench: franka_robot_state_broadcaster/external_wrench_in_base_frame
      trajectory: joint_trajectory_controller/joint_trajectory
    graph:                         # what our planner, MPC and estimator use (the emulator's)
      joint_states: /joint_states
      external_wrench: /external_wrench
      trajectory: /joint_trajectory
      mocap_frames: /mocap/frames
      pump_state: /pump/state
      pump_set: /pump/set
      robot_status: /robot_status
      scene: /scene
    world_frame: world             # franka's base frame is our world frame
    scene_file: ""                 # the measured scene (Scene YAML), published on /scene
    joint_states:
      effort_without_gravity: true # measured torques minus the Panda model's gravity
    wrench:
      negate: true                 # franka reports the wrench the robot exerts
    commands:
      effort_includes_gravity: false  # our MPC's efforts exclude gravity already
      max_plan_age: 0.2            # s a plan's stamp may lag the robot's time
      max_future: 0.05             # s it may lead it
      max_start_error: 0.2         # rad between the plan now and the measured joints
      max_hold_jump: 0.05          # rad a one-point plan (a hold) may be from the joints
      stop_deceleration: 5.0       # rad/s^2: a stop slows the joints to rest, then holds
      send_effort: true            # feed-forward efforts: joint_trajectory_controller >= 4.22.0
                                   # (Jazzy); false on Humble or older Jazzy (they refuse them)
      zero_final_velocity: true    # a plan's last point at rest (the controller's default
                                   # allow_nonzero_velocity_at_trajectory_end: false)
      max_plan_jump: 0.1           # rad a new plan may be from the running plan now
      position_margin: 0.0         # rad kept clear of the joint limits (with a margin, set
                                   # the MPC's joint_margin wider, e.g. 0.02 and 0.03)
      step_velocity_tolerance: 1.2 # x the velocity limits, implied by successive points
      timeout: 0.25                # s without a new plan while one runs: stop
      state_timeout: 0.1           # s without franka joint states: refuse commands
    # limits.lower, .upper, .velocity, .torque: unset, the datasheet of the robot joint_prefix
    # names (panda_: the Panda's, fr3_: the FR3's); set all four to override.
    workspace:                     # m, base frame: the box the tool tip stays in (the
      low: [0.25, -0.40, 0.08]     # container and the way to it); a plan leaving it is
      high: [0.85, 0.40, 0.80]     # refused
    safety:
      force_limit: 30.0            # N of external force: force stop until ~/clear_fault
    pump:
      backend: trigger             # trigger | set_bool | none
      vacuum_service: vacuum_gripper/vacuum    # std_srvs/Trigger each, like Franka's actions
      dropoff_service: vacuum_gripper/dropoff
      stop_service: vacuum_gripper/stop
      set_bool_service: vacuum_gripper/set_vacuum  # std_srvs/SetBool (backend set_bool)
      part_present_topic: ""       # std_msgs/Bool from the adapter; "" = none
      vacuum_topic: ""             # std_msgs/Float64 in mbar; "" = none
      min_vacuum: 0.0              # mbar below which a held part counts as lost; 0 = off
      timeout: 3.0                 # s to wait for the backend
      held_object: ""              # "" = the scene's object to pack
    pose_topics:
      format: "/{body}/pose"       # natnet_ros2; vrpn_mocap: "/vrpn_mocap/{body}/pose"
      bodies: [crate, passata, tomato_can, soup_can, tuna_can, tea_box, biscuit_box]
    mocap:
      array_topic: ""              # a geometry_msgs/PoseArray of pose_topics.bodies instead
      rate: 120.0                  # Hz of /mocap/frames
      timeout: 0.1                 # s without a fresh pose: the body is invalid
      container_body: crate        # register through the container (the scene's pose)
      transform: [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]  # mocap frame in the world, if no container
      quaternion_tolerance: 0.01
    rates:
      status: 50.0                 # Hz of /robot_status and /pump/state
    log_throttle: 2.0
