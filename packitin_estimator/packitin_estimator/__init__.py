"""Physics-aware object state estimation: mocap poses when an object is seen, physics
predictions when it is hidden."""
