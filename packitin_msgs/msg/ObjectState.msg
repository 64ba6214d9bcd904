# Estimated state of one object in the container.
uint8 SOURCE_OBSERVED = 0   # the pose comes from a fresh, valid motion-capture measurement
uint8 SOURCE_PREDICTED = 1  # the object is not seen: the pose is predicted with physics

string name
geometry_msgs/Pose pose
geometry_msgs/Twist twist          # linear m/s and angular rad/s, world frame
uint8 source
float64 time_since_seen            # seconds since the last valid measurement; inf if never seen
