"""GA3C's cell-move rollouts (the paper's action space): K rollouts on the grid, ranked, or completed by A*.

:func:`solve_cells` rolls the policy out on the problem's grid; :func:`solve_cells_on_view` does it
on a coarser view of a finer grid and checks the path it maps back on the grid itself. A rollout
fails on the step limit, on a loop (a cell visited ``loop_visits`` times) or on a refused move;
with ``fallback="astar"`` a failed plan is completed by A* from the rollout's closest approach to
the target, or replaced by A*'s path when that does not connect; the stats say which.
"""

from __future__ import annotations

from itertools import product

import numpy as np
import torch

from ..anatomy.grid import OccupancyGrid
from ..space.validity import polylines_keep_clearance
from .astar import AStarPlanner
from .contract import PlanningProblem, PlanResult, PlanStatus, Stopwatch
from .ga3c_policy import Rollout, close_running, default_batch, past_drop, plan_status, running_rollouts
from .ga3c_ranking import rank_paths


def solve_cells_on_view(planner, problem: PlanningProblem, network, view: OccupancyGrid, factor: int,
                   clock: Stopwatch) -> PlanResult:
    """Cell-move rollouts on the model-resolution view, mapped back and checked on the grid."""
    start = nearest_free_view_cell(view, factor, problem.start_cell)
    goal = nearest_free_view_cell(view, factor, problem.goal_cell)
    if start is None or goal is None or start == goal:
        # The conservative view closes this end: plan at full resolution instead.
        result = solve_cells(planner, problem, network, clock)
        result.stats["planning_view"] = {"factor": 1, "reason": "an end is closed in the coarser view"}
        return result
    coarse = solve_cells(planner, PlanningProblem(view, start, goal, seed=problem.seed, device=problem.device), network,
                         clock)
    view_stats = {"factor": factor, "spacing_mm": [float(v) for v in view.spacing_mm]}
    if not coarse.success:
        return PlanResult.failure(planner.name, problem.grid, coarse.status, coarse.reason, clock.elapsed_s,
                                  {**coarse.stats, "planning_view": view_stats})
    fine = coarse.waypoints_ijk * factor + (factor - 1) / 2.0
    fine[0], fine[-1] = problem.start_cell, problem.goal_cell
    stats = {**coarse.stats, "planning_view": view_stats}
    if not polylines_keep_clearance(problem.grid, [fine])[0]:
        return PlanResult.failure(planner.name, problem.grid, PlanStatus.INFEASIBLE,
                                  "the path planned on the model-resolution view loses the catheter's clearance "
                                  "on the full-resolution grid", clock.elapsed_s, stats)
    return PlanResult.from_waypoints(planner.name, problem.grid, fine, clock.elapsed_s, stats)


def solve_cells(planner, problem: PlanningProblem, network, clock: Stopwatch) -> PlanResult:
    """Cell-move rollouts on the problem's grid."""
    grid = problem.grid
    batch = default_batch(planner, network.env_config.action_space, grid.ndim)
    env = planner._environment(grid, network.env_config, batch)
    for rollout in range(batch):
        env.set_state(rollout, 0, problem.start_cell, problem.goal_cell)
    policy = planner._policy(network, batch, int(problem.seed))
    # Work on the environment's flat cell indices; cells are unravelled once at the end.
    trail = [env.position.copy()]
    goal_flat = int(env.target[0])
    visits = [{int(env.position[r]): 1} for r in range(batch)]
    status = [Rollout.RUNNING] * batch
    ends = [0] * batch
    max_steps = env.max_steps
    steps = 0
    first_success_step = None
    with torch.inference_mode():
        while steps < max_steps and Rollout.RUNNING in status:
            if past_drop(steps, first_success_step):
                break
            actions = policy.act(env, running_rollouts(status))
            before = trail[-1]
            env.step(actions)
            steps += 1
            after = env.position.copy()
            trail.append(after)
            for rollout in range(batch):
                if status[rollout] is not Rollout.RUNNING:
                    continue
                flat = int(after[rollout])
                ends[rollout] = steps
                if flat == int(before[rollout]):
                    status[rollout] = Rollout.INADMISSIBLE_MOVE
                    ends[rollout] = steps - 1
                elif flat == goal_flat:
                    status[rollout] = Rollout.SUCCESS
                    if first_success_step is None:
                        first_success_step = steps
                else:
                    count = visits[rollout].get(flat, 0) + 1
                    visits[rollout][flat] = count
                    if count >= planner.loop_visits:
                        status[rollout] = Rollout.LOOP
    close_running(status, first_success_step)
    cells = _unflatten_trails(env, np.stack(trail), ends)
    return _finish(planner, problem, [np.asarray(path, float) for path in cells], status, steps, clock, "grid",
                        max_steps=max_steps)


def _finish(planner, problem: PlanningProblem, paths: list[np.ndarray], status: list[Rollout], steps: int,
            clock: Stopwatch, action_space: str, max_steps: int) -> PlanResult:
    """Rank the successful cell-move rollouts, or report the failure (and fall back when asked)."""
    grid = problem.grid
    stats = {"mode": planner.mode, "action_space": action_space, "rollouts": len(paths), "steps": steps,
             "successful_rollouts": sum(s is Rollout.SUCCESS for s in status), "fallback": None,
             "model": str(planner.model_file(grid.ndim))}
    successes = [r for r in range(len(paths)) if status[r] is Rollout.SUCCESS]
    candidates = [paths[r] for r in successes]
    if candidates:
        best = rank_paths(grid, candidates, problem.resolved_device.kappa_max_per_mm, planner.conversion)
        if best is not None:
            stats["chosen_rollout"] = successes[best]
            return PlanResult.from_waypoints(planner.name, grid, candidates[best], clock.elapsed_s, stats)
        for rollout in successes:
            status[rollout] = Rollout.UNSAFE
    reasons = [state.reason(max_steps, planner.loop_visits) for state in status]
    reason = reasons[0]
    stats["failure_reasons"] = sorted(set(reasons))
    if planner.fallback == "astar":
        return _astar_fallback(planner, problem, paths, reason, clock, stats)
    return PlanResult.failure(planner.name, grid, plan_status(status), reason, clock.elapsed_s, stats)


def _unflatten_trails(env, trail: np.ndarray, ends: list[int]) -> list[list[tuple]]:
    """(steps + 1, K) flat padded indices -> per rollout the list of grid cells it visited."""
    ijk = env.maps.cells_of(0, trail)                                        # (S, K, ndim)
    return [[tuple(int(v) for v in ijk[t, r]) for t in range(ends[r] + 1)] for r in range(trail.shape[1])]


def _astar_fallback(planner, problem, cells, reason, clock, stats) -> PlanResult:
    grid = problem.grid
    spacing = grid.spacing_mm
    goal = np.asarray(problem.goal_cell)
    # The rollout that came closest to the target, cut at its closest cell.
    best_rollout, best_index, best_distance = 0, 0, np.inf
    for rollout, path in enumerate(cells):
        distances = np.linalg.norm((np.asarray(path) - goal) * spacing, axis=1)
        index = int(np.argmin(distances))
        if distances[index] < best_distance:
            best_rollout, best_index, best_distance = rollout, index, float(distances[index])
    prefix = np.asarray(cells[best_rollout][:best_index + 1], float)
    astar = AStarPlanner()
    # A steering tip is between cells: A* continues from the nearest one, when it is free.
    join_cell = tuple(int(v) for v in np.rint(prefix[-1]))
    joinable = bool(grid.contains_index(np.asarray(join_cell))[0]) and not grid.occupancy[join_cell]
    completion = astar.solve(PlanningProblem(grid, join_cell, problem.goal_cell)) if joinable else None
    stats["ga3c_failure"] = reason
    if completion is not None and completion.success and best_index > 0:
        path = np.vstack([np.asarray(prefix[:-1]), completion.waypoints_ijk])
        stats["fallback"] = "astar-completed"
        stats["ga3c_prefix_cells"] = len(prefix)
    else:
        replacement = astar.solve(PlanningProblem(grid, problem.start_cell, problem.goal_cell))
        if not replacement.success:
            return PlanResult.failure(planner.name, grid, replacement.status, replacement.reason, clock.elapsed_s,
                                      stats)
        path = replacement.waypoints_ijk
        stats["fallback"] = "astar-replaced"
    return PlanResult.from_waypoints(planner.name, grid, path, clock.elapsed_s, stats)


def nearest_free_view_cell(view: OccupancyGrid, factor: int, cell) -> tuple[int, ...] | None:
    """The free view cell holding a full-resolution cell, or else the free one among its neighbours
    whose centre is nearest it (the conservative view can close a cell next to an obstacle)."""
    cell = np.asarray(cell, float)
    home = (cell // factor).astype(int)
    best, best_distance = None, np.inf
    for offset in product((0, -1, 1), repeat=view.ndim):
        candidate = home + np.asarray(offset)
        if np.any(candidate < 0) or np.any(candidate >= view.shape) or view.occupancy[tuple(candidate)]:
            continue
        distance = float(np.linalg.norm(candidate * factor + (factor - 1) / 2.0 - cell))
        if not any(offset):
            return tuple(int(v) for v in candidate)
        if distance < best_distance:
            best, best_distance = tuple(int(v) for v in candidate), distance
    return best
