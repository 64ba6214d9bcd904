# State of the vacuum pump at the end effector.
uint8 STATE_OFF = 0        # no vacuum
uint8 STATE_HOLDING = 1    # vacuum on and an object attached
uint8 STATE_VACUUM_NO_OBJECT = 2  # vacuum on but nothing attached
uint8 STATE_DETACHED = 3   # the object was lost while vacuum was on (pull-off limit exceeded)
uint8 STATE_ERROR = 4      # the pump reported an error (see error)

std_msgs/Header header
uint8 state
string attached_object     # name of the held object; empty when none
float64 vacuum_level       # mbar below ambient (the real pump's unit is 10 mbar)
float64 pull_force         # N, force pulling the object off the tip
float64 moment             # Nm, moment about the tip
string error
