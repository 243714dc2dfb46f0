"""Plan one pair and measure it: the one sequence the CLI, the Slicer Logic, the protocol and the demo share.

:func:`plan_and_measure` solves a problem with a planner, converts a returned path with the shared
trajectory conversion and measures it (:mod:`..trajectory`), and :meth:`MeasuredPlan.record` makes
the flat record every front end prints, tabulates or saves.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..trajectory import DEFAULT_CONVERSION, DEFAULT_KAPPA_MAX_PER_MM, DEFAULT_STEP_MM, TrajectoryMetrics, evaluate_path
from .contract import Planner, PlanningProblem, PlanResult

# Metric keys a failed plan reports as None (the CLI's JSON keeps its shape either way).
SUMMARY_METRICS = ("length_mm", "max_curvature_per_mm", "min_clearance_mm", "mean_clearance_mm", "smoothness_index",
                   "feasible", "collision_free")


@dataclass
class MeasuredPlan:
    """A plan, and on success its measured trajectory (``trajectory_ras``, every ``step_mm``) and metrics."""

    result: PlanResult
    trajectory_ras: np.ndarray | None
    metrics: TrajectoryMetrics | None

    def record(self) -> dict:
        """The plan's flat record: planner, status, reason, time, fallback, GA3C's rollout facts
        and, on success, every metric (``TrajectoryMetrics.to_dict``)."""
        result = self.result
        record = {"planner": result.planner, "success": result.success, "status": result.status.value,
                  "reason": result.reason, "time_s": result.time_s, "fallback": result.stats.get("fallback")}
        if result.planner == "ga3c":
            record["action_space"] = result.stats.get("action_space")
            record["rollouts"] = result.stats.get("rollouts")
            record["reversed_rollouts"] = result.stats.get("reversed_rollouts", 0)
            record["meeting"] = "chosen_meeting" in result.stats
        if self.metrics is not None:
            record.update(self.metrics.to_dict())
        return record


def plan_and_measure(planner: Planner, problem: PlanningProblem,
                     kappa_max_per_mm: float = DEFAULT_KAPPA_MAX_PER_MM, conversion: str = DEFAULT_CONVERSION,
                     step_mm: float = DEFAULT_STEP_MM) -> MeasuredPlan:
    """Solve ``problem`` with ``planner``; a returned path is converted and measured on the problem's grid."""
    result = planner.solve(problem)
    if not result.success:
        return MeasuredPlan(result, None, None)
    points, metrics = evaluate_path(result.waypoints_ras, problem.grid, step_mm, kappa_max_per_mm, conversion)
    return MeasuredPlan(result, points, metrics)
