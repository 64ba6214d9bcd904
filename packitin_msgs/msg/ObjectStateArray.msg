# Estimated states of the objects in the container at one instant.
std_msgs/Header header
ObjectState[] objects
