# How the held object goes down into its pack pose, from an insertion search: its pose over
# time, tilted entries and sideways pushes included. No points: no path.
float64[] times                 # s from the INSERT's start, increasing
geometry_msgs/Point[] positions   # the held object's centre, world frame
geometry_msgs/Vector3[] z_axes    # its z axis, world frame
geometry_msgs/Vector3[] forces    # N, world frame: the search's push on the tool there
                                  # (beyond carrying it); empty = not known
bool reached_base               # the searched motion got it down to the pack pose
float64 max_push                # N, the largest push along the searched motion
float64 search_time             # s, wall clock
