"""Closed-loop driving: Bench2Drive's controller, route planner and metrics, the local benchmark on the
synthetic world's simulator (``echop drive``) and the Bench2Drive/CARLA agent."""
