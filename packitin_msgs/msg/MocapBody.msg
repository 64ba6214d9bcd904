# One rigid body of a motion-capture frame.
# Motion-capture drivers do not say when a body is lost; this message does. When valid is false
# the pose is the last one the cameras reported (or zero if never seen) and must not be trusted.
string name
geometry_msgs/Pose pose
bool valid
