# The scene a run starts from: container, its contents and the object to pack.
# Published latched (transient_local) by the simulator so late joiners and bags have it.
std_msgs/Header header
string scene_id
int64 seed                       # generator seed; -1 when loaded from a file
string source_file               # file the scene was loaded from; empty when generated
geometry_msgs/Pose container_pose  # pose of the container's floor centre
float64[3] container_size        # inner width (x), length (y), wall height (z), m
float64 h_max                    # objects must be below this height above the floor to be inside
ObjectDescription object_to_pack
ObjectDescription[] objects      # objects already in the container
