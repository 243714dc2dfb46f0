"""Stage 2 of the pipeline: planners on the shared occupancy grid (A*, RRT*, and GA3C)."""

from .base import PlanningProblem, PlanResult, make_planner, planner_names

__all__ = ["PlanResult", "PlanningProblem", "make_planner", "planner_names"]
