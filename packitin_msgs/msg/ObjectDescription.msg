# Geometry and physical properties of one object, as the world model knows it.
uint8 SHAPE_BOX = 0
uint8 SHAPE_CYLINDER = 1

string name
uint8 shape
float64[3] size        # box: full extents x, y, z (m); cylinder: radius, radius, height (m)
float64 mass           # kg
float64 friction       # sliding friction coefficient
geometry_msgs/Pose pose  # initial pose in the world frame
