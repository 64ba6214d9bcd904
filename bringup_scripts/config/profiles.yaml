# Simulation profiles for the demo and the benchmark: {profile: {node: {parameter: value}}},
# laid over each node's own YAML. Parameter names are the nodes' (`ros2 param list`).
ideal:  # the paper's simulation: rigid pump, every object seen exactly, no model mismatch
  hardware:
    held_mode: rigid
    mocap.occlusion: false
    mismatch.enabled: false
    safety.force_limit: 0.0
realistic:  # what the paper's hardware had and its simulation did not (its Table I)
  hardware: &realistic_hardware
    held_mode: suction          # lets go beyond 40 N pull-off or 2 Nm about the tip
    mocap.occlusion: true       # the arm and the held object hide objects from the cameras
    mocap.min_rays_start: 3     # OptiTrack Motive's reconstruction defaults: a body is
    mocap.min_rays_continue: 2  # found by 3 cameras, kept while 2 see it
    mocap.position_noise: 0.001  # m, OptiTrack-like
    mocap.rotation_noise: 0.005  # rad
    mismatch.enabled: true      # emulated masses and frictions off the models' by up to 20 %
    safety.force_limit: 40.0    # N at the end effector stops the robot (a force failure)
realistic_occluded:  # realistic, with the mocap's view blocked by the container's walls too
  hardware:
    <<: *realistic_hardware
    mocap.markers_on_top: true  # rays to each body's top face, where its markers sit
    mocap.opaque_static: true   # the container's walls hide what is behind them
