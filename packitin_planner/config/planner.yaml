# Parameters of the placement planner node (packitin_planner). Every one is described by
# `ros2 param describe /planner <name>`; these are the defaults (the paper's S, M, W and beta).
planner:
  ros__parameters:
    num_samples: 300              # S, when a request says 0
    settle_steps: 30              # M, when a request says 0
    max_samples: 5000             # larger requests are capped (the response says so)
    max_settle_steps: 500
    weights: [1.0, 1.0, 10.0]     # W = (w_x, w_y, w_z) on each object's displacement in J
    beta: 1000.0                  # weight of each lasting penetration in J
    penetration_threshold: 0.002  # m: deeper contacts after M steps are lasting penetrations
    # Beyond the paper (0 / 0.0 give its planner): the last third of the S samples scatter
    # around the settled poses of the first round's 8 best; the carton is grown by 4 mm sideways
    # in the planner's model, so that a pose with less room than the MPC's placement error
    # costs what pushing its neighbours costs.
    refine_fraction: 0.3333333333333333
    refine_elites: 8
    refine_spread_xy: 0.01        # m
    refine_spread_yaw: 0.15       # rad
    object_padding: 0.004         # m, read-only
    # Beyond the paper: the pump housing (4 cm radius) goes below the walls' top when the carton
    # is at the floor; its disc, with 4 mm of room, must fit inside the walls too (0 = ignore).
    tool_radius: 0.044            # m
    # Beyond the paper: the 16 cheapest samples are also brought down from
    # above the objects under them, held upright as the arm holds the carton, at 0.2 m/s and
    # 10 N besides its weight; what one stays above the floor by (beyond 3 mm) is added to J
    # at w_z, so a pose on a box's flat top loses to one the carton can reach (0 = off).
    descent_candidates: 16
    descent_speed: 0.2            # m/s
    descent_force: 10.0           # N
    descent_settle_steps: 10
    descent_tolerance: 0.003      # m
    blocked_rise: 0.01            # m more up than that and the pose is blocked (response)
    # Beyond the paper: when every descent stays up, the 16 floor poses whose footprint overlaps
    # the objects' least (gaps a few millimetres wide that uniform samples miss) are scored and
    # brought down too, and the answer is the cheapest of all brought down (0 = off: the
    # default while the MPC's PRE-PACK to one such answer goes unstable in the graph; README).
    fallback_candidates: 0
    threads: 2                    # rollout threads, pinned (results reproducible per count)
    timestep: 0.006               # s, the planner's physics step (the MPC's)
    state_source: estimator       # estimator (/estimator/objects) | ground_truth (/ground_truth/objects)
    scene_file: ""                # a saved scene for the geometry; empty = the latched /scene topic
    catalogue_file: ""            # container walls and packable objects; empty = packitin_core's
    markers: true                 # publish /plan_placement/markers (latched MarkerArray)
