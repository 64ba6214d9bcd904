"""Physics-informed placement planner, served as /plan_placement."""
