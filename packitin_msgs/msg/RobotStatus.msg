# Mode of the robot (emulated or real) and the reason for a stop.
uint8 MODE_HOLDING = 0      # no fresh command: holding position
uint8 MODE_TRACKING = 1     # tracking the latest joint trajectory
uint8 MODE_FORCE_STOP = 2   # safety stop: the external force exceeded the limit; holding
uint8 MODE_ERROR = 3        # any other fault (see fault)

std_msgs/Header header
uint8 mode
string fault               # why the robot stopped; empty when there is no fault
float64 external_force     # N, magnitude of the external force at the end effector
float64 force_limit        # N, the safety threshold in force; 0 when disabled
