# One motion-capture frame: every tracked rigid body, each with its own validity.
# header.frame_id is the frame the poses are expressed in (the world / container frame).
std_msgs/Header header
uint64 frame_number
MocapBody[] bodies
