# Parameters of the physics-based object state estimator (packitin_estimator). Every one is
# described by `ros2 param describe /estimator <name>`; these are the defaults. Under the
# simulator add `-p use_sim_time:=true` (the publishing timer then runs on /clock).
estimator:
  ros__parameters:
    rate: 60.0                 # Hz (node clock) of /estimator/objects
    timestep: 0.002            # s, the estimator model's physics step
    lost_timeout: 0.1          # s without a fresh valid mocap frame: the body is lost (predicted)
    max_extrapolation: 0.05    # s the arm is extrapolated past its latest joint state
    max_gap: 0.5               # s; a longer jump in input time is not integrated
    velocity_window: 0.1       # s of measurements an observed object's velocity is fitted to
    rest:                      # observed objects at rest: the model holds their mean pose
      speed: 0.02              # m/s; slower is at rest
      deadband: 0.001          # m of apparent motion (mocap noise) before the model follows
      angle_deadband: 0.01     # rad, the same for the orientation
    settle_time: 0.3           # s a hidden object stays simulated after something moving
                               # touched it; hidden objects nothing disturbs keep their pose
    quaternion_tolerance: 0.01 # | |q| - 1 | beyond which a measured orientation is dropped
    reacquire:
      blend_time: 0.5          # s of soft contacts for an object that is seen again
      timeconst: 0.2           # s, their contact time constant (MuJoCo solref)
    max_linear_speed: 1.0      # m/s, cap on predicted objects
    max_angular_speed: 20.0    # rad/s, cap on predicted objects
    joint_names: [panda_joint1, panda_joint2, panda_joint3, panda_joint4, panda_joint5,
                  panda_joint6, panda_joint7]
    pose_topics:
      format: "/{body}/pose"   # natnet_ros2 style; vrpn_mocap: "/vrpn_mocap/{body}/pose"
      bodies: [""]             # bodies that also come as PoseStamped; [""] = none
    use_pump_state: true       # a released held object stops colliding in the model
    time_jump_reset: 1.0       # s back in input time (sim reset, looped bag): restart
    catalogue_file: ""         # container wall thickness and friction; empty = packaged
    log_throttle: 2.0          # s between two warnings about the same kind of bad input
