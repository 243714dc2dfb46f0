"""Plan one pair and measure it: the one sequence the CLI, the Slicer Logic, the protocol and the demo share.

:func:`plan_and_measure` solves a problem with a planner, takes the planner's exact curve when it
has one (curvature-constrained planners) or converts its waypoints with the shared trajectory
conversion, and measures the curve (:mod:`..trajectory`) against the problem's device. **A plan is
a success only when its curve is feasible**: clearance >= the catheter radius everywhere and
curvature <= the device's kappa_max. A planner that reached the target by an infeasible curve gets
the status ``INFEASIBLE``, with the broken constraint as its reason; the curve and its metrics stay
(``reached``), for display and for the paper's comparison of every planner's paths.
:meth:`MeasuredPlan.record` makes the flat record every front end prints, tabulates or saves.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ..errors import PlannerInputError
from ..trajectory import (DEFAULT_CONVERSION, DEFAULT_STEP_MM, MIN_STEP_MM, TrajectoryMetrics, check_step_mm,
                          evaluate_path, trajectory_metrics)
from .contract import Planner, PlanningProblem, PlanResult, PlanStatus

# A path inside a margin by exact distance is planned again with the margins raised by what it
# lacked and this much more, at most this many times (docs/anatomy.md, "The margin, exactly").
MARGIN_RAISE_SLACK_MM = 0.05
MAX_MARGIN_RAISES = 4

# Metric keys a plan that reached nothing reports as None (the CLI's JSON keeps its shape either way).
SUMMARY_METRICS = ("length_mm", "max_curvature_per_mm", "max_curvature_rate_per_mm2", "min_clearance_mm",
                   "margin_shortfall_mm", "mean_clearance_mm", "smoothness_index", "feasible", "collision_free")


@dataclass
class MeasuredPlan:
    """A plan and, when the planner reached the target, its measured curve and metrics.

    ``reached`` says the planner returned a path; ``result.success`` that the path is feasible.
    ``trajectory_ras`` is the measured curve (the planner's exact one, or the conversion's, every
    ``step_mm``) whether or not it is feasible.
    """

    result: PlanResult
    trajectory_ras: np.ndarray | None
    metrics: TrajectoryMetrics | None
    reached: bool = False
    grid: object = dataclasses.field(default=None, repr=False)     # the grid it was measured on

    @property
    def structure_distance_mm(self) -> dict | None:
        """The smallest distance (mm) from the measured curve's axis to each structure's voxel centres
        (None for a plan that reached nothing); computed when asked for, not in every plan."""
        if self.trajectory_ras is None or self.grid is None:
            return None
        from ..anatomy.structures import structure_distances_mm

        return {name: (None if value is None else round(value, 3))
                for name, value in structure_distances_mm(self.grid, self.trajectory_ras).items()}

    def record(self) -> dict:
        """The plan's flat record: planner, success (feasible), reached, status, reason, time,
        fallback, the planner's own facts (``PlanResult.record``: GA3C's rollouts and what its path
        came from) and, for a reached path, every metric (``TrajectoryMetrics.to_dict``)."""
        result = self.result
        record = {"planner": result.planner, "success": result.success, "reached": self.reached,
                  "status": result.status.value, "reason": result.reason, "time_s": result.time_s,
                  "fallback": result.stats.get("fallback"), "exact_curve": result.trajectory_ras is not None}
        record.update(result.record)
        if self.metrics is not None:
            record.update(self.metrics.to_dict())
        distances = self.structure_distance_mm
        if distances is not None:
            record["structure_distance_mm"] = distances
            near = {name: value for name, value in distances.items() if value is not None and name != "outside_brain"}
            record["nearest_structure"] = min(near, key=near.get) if near else None
        return record


def measure_result(result: PlanResult, problem: PlanningProblem, conversion: str = DEFAULT_CONVERSION,
                   step_mm: float = DEFAULT_STEP_MM, judged_on=None) -> MeasuredPlan:
    """Measure a planner's result on its problem and judge its feasibility (see the module docstring).

    ``judged_on`` is the grid the curve is judged on when it is not the one it was planned on (a
    plan again with the margins raised): waypoints are converted on the planning grid, and the
    curve is measured on the user's."""
    check_step_mm(step_mm)          # for every planner, not only those whose waypoints are resampled
    if not result.success:
        return MeasuredPlan(result, None, None, reached=False)
    grid = problem.grid
    judge = grid if judged_on is None else judged_on
    device = problem.resolved_device
    kappa = device.kappa_max_per_mm
    limits = {"rate_limit_per_mm2": device.max_curvature_rate_per_mm2, "straight_entry_mm": device.straight_entry_mm}
    if result.trajectory_ras is not None:
        points = np.asarray(result.trajectory_ras, float)
        spacing = np.linalg.norm(np.diff(points, axis=0), axis=1)
        metrics = trajectory_metrics(points, judge, kappa, step_mm=float(spacing.max()) if len(spacing) else 0.0,
                                     **limits)
    else:
        points, metrics = evaluate_path(result.waypoints_ras, grid, step_mm, kappa, conversion, **limits)
        # The corridor fit moves samples by up to a few percent of a step; the curve is promised
        # sampled at most step_mm apart, so such a fit is redone with a proportionally finer step.
        fit_step = step_mm
        for _ in range(4):
            gaps = np.linalg.norm(np.diff(points, axis=0), axis=1)
            if not len(gaps) or gaps.max() <= step_mm * (1 + 1e-9):
                break
            fit_step = max(MIN_STEP_MM, fit_step * step_mm / float(gaps.max()) * 0.995)
            points, metrics = evaluate_path(result.waypoints_ras, grid, fit_step, kappa, conversion, **limits)
        if judge is not grid:
            metrics = trajectory_metrics(points, judge, kappa, step_mm=metrics.step_mm, **limits)
    failure = metrics.constraint_failure(judge.catheter_radius_mm)
    if failure:
        result = dataclasses.replace(result, status=PlanStatus.INFEASIBLE,
                                     reason=f"reached the target only by an infeasible path: {failure}")
    return MeasuredPlan(result, points, metrics, reached=True, grid=judge)


def end_moves(problem: PlanningProblem, entry_ras, target_ras) -> dict:
    """How far the given entry and target are from the cell centres the planners start and end at
    (RAS, mm): the planners search between cell centres, so a user's exact point moves by up to
    half a voxel diagonal, and the output says by how much."""
    grid = problem.grid
    ends = {}
    for role, given, cell in (("entry", entry_ras, problem.start_cell), ("target", target_ras, problem.goal_cell)):
        given = np.asarray(given, float).reshape(3)
        used = grid.index_to_ras_points(np.asarray(cell, float))
        ends[f"{role}_given_ras"] = [round(float(v), 4) for v in given]
        ends[f"{role}_used_ras"] = [round(float(v), 4) for v in used]
        ends[f"{role}_moved_mm"] = round(float(np.linalg.norm(used - given)), 4)
    return ends


def plan_and_measure(planner: Planner, problem: PlanningProblem, conversion: str = DEFAULT_CONVERSION,
                     step_mm: float = DEFAULT_STEP_MM) -> MeasuredPlan:
    """Solve ``problem`` with ``planner``, then :func:`measure_result`: a success is a feasible path.

    The planners read the clearance map, which is interpolated between voxel centres; a path it
    certifies can come a few tenths of a millimetre inside a margin by exact distance. Such a path
    is planned again on the grid with that structure's margin raised by what it lacked (and a slack
    of :data:`MARGIN_RAISE_SLACK_MM`, doubled at each attempt), up to :data:`MAX_MARGIN_RAISES` times,
    and measured on the user's grid: a success keeps every margin exactly. The time is that of all
    the attempts."""
    check_step_mm(step_mm)                      # before the planning, not after it
    measured = measure_result(planner.solve(problem), problem, conversion, step_mm)
    spent, raised, attempts = measured.result.time_s, {}, 0
    while measured.metrics is not None and measured.metrics.short_of_a_margin_only and attempts < MAX_MARGIN_RAISES:
        # Only the structure the path came too near; another path may lack more than the last one
        # did, so the slack doubles at each attempt.
        name = measured.metrics.margin_shortfall_structure
        raised[name] = raised.get(name, 0.0) + measured.metrics.margin_shortfall_mm + MARGIN_RAISE_SLACK_MM * 2 ** attempts
        attempts += 1
        try:
            retry_problem = dataclasses.replace(problem, grid=problem.grid.with_margins_raised(raised))
            retry_problem.validate()
        except PlannerInputError:               # the entry or the target is within the raised margin
            break
        retry = measure_result(planner.solve(retry_problem), retry_problem, conversion, step_mm,
                               judged_on=problem.grid)
        spent += retry.result.time_s
        if not retry.reached:
            break
        measured = retry
    if attempts:
        result = measured.result
        facts = {"margin_raises": attempts, "margin_raised_mm": {name: round(value, 4) for name, value in raised.items()}}
        measured.result = dataclasses.replace(result, time_s=spent, record={**result.record, **facts},
                                              stats={**result.stats, **facts})
    return measured


def plan_payload(measured, device, grid) -> dict:
    """The plan result's JSON schema (``plan --json`` and its batches): one measured plan's status,
    reason, time, device, waypoints, curve, stats, clearance profile and summary metrics (None where
    the plan failed, with feasible and collision_free False)."""
    import numpy as np

    from ..trajectory import clearance_profile, profile_to_json

    result, record = measured.result, measured.record()
    trajectory = None if measured.trajectory_ras is None else np.round(measured.trajectory_ras, 4).tolist()
    payload = {"planner": result.planner, "success": result.success, "reached": measured.reached,
               "status": result.status.value, "reason": result.reason, "time_s": result.time_s,
               "device": device.to_dict(), "waypoints_ras": np.round(result.waypoints_ras, 4).tolist(),
               # The measured curve of a success; a reached but infeasible path only for display.
               "trajectory_ras": trajectory if result.success else None,
               "best_infeasible": trajectory if measured.reached and not result.success else None,
               "stats": result.stats, **{key: record.get(key) for key in SUMMARY_METRICS},
               "clearance_profile": (profile_to_json(clearance_profile(grid, measured.trajectory_ras))
                                     if measured.reached else None)}
    if not measured.reached:
        payload.update(feasible=False, collision_free=False)
    return payload
