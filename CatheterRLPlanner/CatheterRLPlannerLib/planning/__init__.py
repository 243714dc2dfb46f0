"""Planners on the shared occupancy grid (A*, RRT*, GA3C), one contract and one registry."""

from .contract import InvalidProblemError, Planner, PlanningProblem, PlanResult, PlanStatus
from .registry import make_planner, planner_names, planner_options

__all__ = ["InvalidProblemError", "PlanResult", "PlanStatus", "Planner", "PlanningProblem", "make_planner",
           "planner_names", "planner_options"]
