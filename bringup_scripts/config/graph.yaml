# The graph graph.py starts: for the simulator (`--target sim`, the default) and for a real Panda
# (`--target robot`), the same estimator, planner and MPC; the emulator or the franka bridge
# under them. Each node runs its console script with its package's YAML (paths from the repo
# root); `--params` overrides are laid over these.
sim:
  domain: isolated        # a random ROS_DOMAIN_ID of its own, LOCALHOST discovery
  nodes:                  # use_sim_time: the node runs on the emulator's /clock
    hardware: {executable: packitin_hardware, params: packitin_sim/config/hardware.yaml,
               use_sim_time: false}
    estimator: {executable: packitin_estimator, params: packitin_estimator/config/estimator.yaml,
                use_sim_time: true}
    planner: {executable: packitin_planner, params: packitin_planner/config/planner.yaml,
              use_sim_time: true}
    mpc: {executable: packitin_mpc, params: packitin_mpc/config/mpc.yaml, use_sim_time: true}
robot:
  domain: environment     # franka_ros2's ROS_DOMAIN_ID (0 when unset), LOCALHOST discovery
  nodes:                  # the wall clock: there is no /clock on a robot
    franka_bridge: {executable: packitin_franka_bridge,
                    params: packitin_franka_bridge/config/franka_bridge.yaml, use_sim_time: false}
    estimator: {executable: packitin_estimator, params: packitin_estimator/config/estimator.yaml,
                use_sim_time: false}
    planner: {executable: packitin_planner, params: packitin_planner/config/planner.yaml,
              use_sim_time: false}
    mpc: {executable: packitin_mpc, params: packitin_mpc/config/mpc.yaml, use_sim_time: false}
