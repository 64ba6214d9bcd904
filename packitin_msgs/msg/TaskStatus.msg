# Progress of the packing task, published by the MPC every cycle.
uint8 STAGE_IDLE = 0
uint8 STAGE_PRE_PACK = 1
uint8 STAGE_INSERT = 2
uint8 STAGE_FINE_TUNE = 3
uint8 STAGE_DONE = 4

uint8 OUTCOME_RUNNING = 0
uint8 OUTCOME_SUCCESS = 1
uint8 OUTCOME_TIMEOUT = 2
uint8 OUTCOME_FORCE_FAILURE = 3
uint8 OUTCOME_OBJECT_DETACHED = 4
uint8 OUTCOME_ABORTED = 5

std_msgs/Header header
uint8 stage
uint8 outcome
string message
geometry_msgs/Pose pack_pose        # goal pose of the held object (world frame)
string[] collision_objects          # the list G for the current goal
float64 distance_to_goal            # m, 3D distance of the held object to the pack pose
float64 execution_time              # s since the task started
