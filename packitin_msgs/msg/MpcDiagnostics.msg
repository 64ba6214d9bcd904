# Timing and convergence of one MPC cycle.
std_msgs/Header header
uint64 cycle
uint8 stage                 # TaskStatus.STAGE_*
float64 iteration_time      # s, whole optimiser iteration
float64 derivative_time     # s, nominal rollout and finite-difference derivatives (overlapped)
float64 backward_pass_time  # s
float64 rollout_time        # s, line search (candidate rollouts)
float64 cost                # total cost of the accepted trajectory
float64 cost_reduction      # previous cost minus accepted cost
float64 step_size           # accepted line-search step
float64 regularization      # current Levenberg-Marquardt regulariser
float64 replan_rate         # Hz, trajectories published per second (moving average)
uint32 derivative_interval  # derivatives computed every k-th step
