# Parameters of the MuJoCo hardware node (packitin_hardware). Every one is described by
# `ros2 param describe /hardware <name>`; these are the defaults.
hardware:
  ros__parameters:
    scene_seed: 0              # generated scene (used when scene_file is empty)
    scene_file: ""             # a saved scene (Scene.save) to load instead
    catalogue_file: ""         # object catalogue; empty = packitin_core/config/catalogue.yaml
    timestep: 0.001            # s: physics and the 1 kHz joint controller
    held_mode: suction         # suction (soft hold that can let go) | rigid (the paper's model)
    suction:
      max_pull_force: 40.0     # N along the tool axis before the cup lets go
      max_moment: 2.0          # Nm about the tip before the cup peels off
      time_constant: 0.005     # s, stiffness of the hold
    mismatch:
      enabled: false           # emulated masses/frictions differ from the catalogue's
      seed: 0
      mass_range: 0.2
      friction_range: 0.2
    controller:                # tau = tau_ff + Kp (q_d - q) + Kd (qd_d - qd), the paper's gains
      kp: [100.0, 100.0, 100.0, 100.0, 100.0, 60.0, 60.0]
      kd: [75.0, 75.0, 75.0, 75.0, 20.0, 12.0, 12.0]
      command_timeout: 0.25    # s without a new trajectory: hold position
      max_future: 0.1          # s a trajectory's stamp may be ahead of the clock
      command_delay: 0.0       # s after its stamp that a trajectory takes effect (lockstep
                               # benchmarks: lockstep_lead, a plan's time to compute)
    safety:
      force_limit: 0.0         # N at the end effector that stops the robot; 0 = off
    mode: realtime             # realtime | lockstep
    speed_factor: 1.0          # multiple of real time; 0 = as fast as possible
    lockstep_lead: 0.04        # s physics may run past the latest command's stamp (lockstep)
    start_paused: false
    rates:                     # Hz of sim time
      joint_states: 500.0      # the controller runs at 1 kHz; publishing costs the 1 kHz loop
      clock: 500.0
      wrench: 250.0
      mocap: 120.0
      ground_truth: 120.0
      status: 50.0
    mocap:
      cameras: [0.0]           # x,y,z,x,y,z,... ; [0.0] = six cameras on a ring above the container
      occlusion: true
      min_rays_start: 1        # cameras that must see a lost body to find it again
      min_rays_continue: 1     # cameras that must see a tracked body to keep it
      markers_on_top: false    # look at each body's top face (its markers), not its centre
      opaque_static: false     # the container's walls block the view (false: seen through)
      position_noise: 0.0      # m
      rotation_noise: 0.0      # rad
      seed: 0
    render:
      output_dir: out/renders
