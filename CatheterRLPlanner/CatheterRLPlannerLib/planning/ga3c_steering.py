"""GA3C's steering rollouts: a continuous catheter tip whose every step is an arc within κ_max.

A model trained in the steering action space (:mod:`..rl.steer_env`) plans paths that are
**feasible by construction**: every step is an arc at a fraction of the device's κ_max, and after
every step each rollout tries the one arc from its tip to its goal (:func:`.ga3c_connections.goal_arcs`);
when that arc is within κ_max and keeps the clearance on the user's grid, the rollout ends with a
path, the exact chain of its arcs and that arc. Forward rollouts go from the entry to the
target; reversed ones (``reversed_fraction`` of them) from the target to the entry, read in
reverse. Where no rollout connects, :func:`.ga3c_connections.connect_trails` and then
:func:`.ga3c_insertions.reaim_insertions` are tried, and :func:`.ga3c_ranking.best_curve` picks the plan.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..anatomy.grid import OccupancyGrid
from ..errors import PlannerInputError
from ..rl.steer_env import bend_directions
from ..space.curves import PIECE_WIDTH, CurveChecker, pack_pieces
from .arcs import curve_result, directions_around
from .contract import PlanningProblem, PlanResult, Stopwatch
from .ga3c_cells import nearest_free_view_cell
from .ga3c_connections import arc_shortfalls, connect_trails, goal_arcs
from .ga3c_insertions import REAIM_STREAM, first_spread, reaim_insertions
from .ga3c_policy import (Rollout, after_step, RolloutPolicy, check_model_device, close_running, default_batch,
                          past_drop, plan_status)
from .ga3c_ranking import best_curve

# The fraction of steering rollouts planned from the target back to the entry (see the module
# docstring): the crowded end of a path is near the target, and a rollout that starts there may
# leave it at any heading, where one that ends there must arrive at whatever heading it has.
DEFAULT_REVERSED_FRACTION = 0.5
# The share of each kind of steering rollout inserted between the training cone and the device's own
# (wider) single-arc cone, per dimension (_cover_device_cone): a quarter in 2D reaches
# the pairs the training cone misses; in 3D the cone's ring is sampled anyway. The measurements
# behind it are in docs/benchmarks.md ("GA3C's constants").
DEVICE_CONE_SHARE = {2: 0.25, 3: 0.0}


@dataclass
class ViewFrame:
    """The rollout environment's frame against the user's grid: the view's mm frame is the grid's
    shifted by ``offset_mm`` (half a view voxel less half a grid voxel), its voxels ``spacing`` mm."""

    ndim: int
    offset_mm: np.ndarray
    spacing: np.ndarray

    def to_view(self, point_mm: np.ndarray) -> np.ndarray:
        """Points in the user's grid's mm frame as the view's continuous indices."""
        return (point_mm - self.offset_mm)[..., :self.ndim] / self.spacing[:self.ndim]

    def tips_mm(self, env, rollouts) -> np.ndarray:
        """The rollouts' tips (the environment's view indices) in the user's grid's mm frame."""
        tips = env.position[rollouts, :3] * self.spacing + self.offset_mm
        tips[:, self.ndim:] = 0.0
        return tips


def rollout_view(planner, problem: PlanningProblem, network, view: OccupancyGrid, factor: int, batch: int):
    """(the rollout environment, the grid it rolls out on, its coarsening factor, its ViewFrame): the
    model-resolution view, or the grid itself where the conservative view closes an end."""
    grid = problem.grid
    ndim = grid.ndim
    if factor > 1 and (nearest_free_view_cell(view, factor, problem.start_cell) is None
                       or nearest_free_view_cell(view, factor, problem.goal_cell) is None):
        view, factor = grid, 1
    env = planner._environment(view, network.env_config, batch)
    offset_mm = np.zeros(3)
    offset_mm[:ndim] = (factor - 1) / 2.0 * grid.spacing_mm
    spacing = np.ones(3)
    spacing[:ndim] = view.spacing_mm
    return env, view, factor, ViewFrame(ndim, offset_mm, spacing)


def solve_steering(planner, problem: PlanningProblem, network, card: dict, view: OccupancyGrid, factor: int,
                    clock: Stopwatch) -> PlanResult:
    """Rollouts in the bounded-curvature steering MDP (rl.steer_env), feasible by construction.

    Every step is an arc at a fraction of the device's κ_max. After every step each rollout
    tries the one arc from its tip to its goal (the target, or the entry for a reversed
    rollout); within κ_max and keeping the clearance on the user's grid, it ends the rollout
    with a path: the exact chain of its arcs and that arc. The plan is the best of them
    (:func:`.ga3c_ranking.best_curve`), checked whole on the user's grid.
    """
    grid = problem.grid
    ndim = grid.ndim
    if planner.fallback == "astar":
        raise PlannerInputError("the A* fallback completes cell-move rollouts; a steering model's fallback is "
                                "'lattice' (A*'s cell paths exceed the curvature limit)")
    device = problem.resolved_device
    kappa = check_model_device(card, device, planner.model_file(ndim))
    batch = default_batch(planner, "steer", ndim)
    checker = planner.prepared.get(grid, CurveChecker)
    env, view, factor, frame = rollout_view(planner, problem, network, view, factor, batch)
    entry_mm, target_mm = checker.cell_to_mm(problem.start_cell), checker.cell_to_mm(problem.goal_cell)
    to_view = frame.to_view
    tips_mm = lambda rollouts: frame.tips_mm(env, rollouts)

    # Forward rollouts go from the entry to the target, reversed ones (the last of the batch)
    # from the target to the entry. The first of each kind starts straight at its goal, the
    # others at headings within the training cone: the heading is the planner's choice.
    fraction = DEFAULT_REVERSED_FRACTION if planner.reversed_fraction is None else planner.reversed_fraction
    reversed_count = int(round(fraction * batch)) if batch > 1 else 0
    first_reversed = batch - reversed_count
    is_reversed = np.arange(batch) >= first_reversed
    goals_mm = np.where(is_reversed[:, None], entry_mm, target_mm)
    starts_view = np.where(is_reversed[:, None], to_view(target_mm), to_view(entry_mm))
    goals_view = np.where(is_reversed[:, None], to_view(entry_mm), to_view(target_mm))
    env.set_kappa(kappa)
    env.set_states(range(batch), 0, starts_view, goals_view)
    env.draw_headings([r for r in range(batch) if r not in (0, first_reversed)], int(problem.seed))
    _cover_device_cone(env, int(problem.seed), kappa, first_reversed, to_view(entry_mm), to_view(target_mm),
                            target_mm - entry_mm)
    found: dict[int, np.ndarray] = {}            # rollout -> its path's pieces, from its own start
    insertions = env.heading[:, :3].copy()
    policy = planner._policy(network, batch, int(problem.seed))
    status, steps, pieces, counts, shortfall = _roll_out(env, policy, checker, kappa, goals_mm, tips_mm, found,
                                                         planner.connect_at_insertion)
    path_from, two_arc, search = "rollouts", None, None
    if not found:
        # Every rollout has ended or stopped being stepped: its tip is where its trail ends.
        two_arc = connect_trails(checker, pieces, counts, tips_mm(np.arange(batch)), env.heading[:, :3],
                                       goals_mm, is_reversed, kappa, env.step_mm)
        if two_arc is not None:
            found[two_arc[0]] = two_arc[1]
            status[two_arc[0]] = Rollout.SUCCESS
            path_from = "trail connection"
    if not found and batch > 1 and planner.reaim_insertions:
        chord_mm = float(np.linalg.norm(target_mm - entry_mm))
        spread = first_spread(network.env_config.heading_cone_deg, kappa, chord_mm)
        kinds = (np.arange(first_reversed), np.arange(first_reversed, batch))
        starts_mm = np.where(is_reversed[:, None], target_mm, entry_mm)
        rng = np.random.default_rng([int(problem.seed), REAIM_STREAM])
        search = reaim_insertions(checker, insertions, shortfall, kinds, starts_mm, goals_mm, kappa, spread, rng,
                                   planar=ndim == 2)
        found.update(search.found)
        for rollout in search.found:
            status[rollout] = Rollout.SUCCESS
            path_from = "re-aimed insertion"
    stats = {"mode": planner.mode, "action_space": "steer", "rollouts": batch, "steps": steps,
             "reversed_rollouts": reversed_count, "kappa_max_per_mm": kappa, "fallback": None,
             "model": str(planner.model_file(ndim)),
             "planning_view": {"factor": factor, "spacing_mm": [float(v) for v in view.spacing_mm]}}
    chosen_rollout, best = best_curve(checker, problem, found, is_reversed)
    stats["successful_rollouts"] = len(found)
    stats["connection"] = "one arc" if two_arc is None else "two arcs"
    stats["reaim_batches"] = 0 if search is None else search.batches
    stats["insertion_shortfall_mm2"] = [float(shortfall.min())] + ([] if search is None else search.best_mm2)
    if found:
        stats["path_from"] = path_from
    if best is not None:
        # 1 is a single arc from the insertion, planned before the policy's first step.
        stats.update(chosen_rollout=chosen_rollout, chosen_reversed=bool(is_reversed[chosen_rollout]),
                     chosen_pieces=len(found[chosen_rollout]))
        return curve_result(planner.name, checker, best, clock, stats)
    for rollout in found:
        status[rollout] = Rollout.UNSAFE
    reasons = [state.reason(env.max_steps, planner.loop_visits) for state in status]
    stats["failure_reasons"] = sorted(set(reasons))
    return PlanResult.failure(planner.name, grid, plan_status(status), reasons[0], clock.elapsed_s, stats)


def _roll_out(env, policy: "RolloutPolicy", checker: CurveChecker, kappa: float, goals_mm: np.ndarray, tips_mm,
              found: dict, connect_at_insertion: bool = True):
    """One round of the batch's rollouts from the states set in ``env``, trying each tip's arc to
    its goal after every step; a rollout whose arc is valid adds its path to ``found``.

    Returns (status per rollout, steps, pieces (steps + 1, K, PIECE_WIDTH), pieces per rollout,
    (K,) the clearance shortfall of each rollout's arc from its insertion, inf beyond κ_max).
    """
    batch, ndim = env.n_envs, env.ndim
    pieces = np.zeros((env.max_steps + 1, batch, PIECE_WIDTH))
    counts = np.zeros(batch, np.int64)
    status = [Rollout.RUNNING] * batch
    alive = np.ones(batch, bool)
    steps = 0
    first_success_step = None

    def connect(rollouts: np.ndarray, accept: bool = True):
        nonlocal first_success_step
        within, valid, closing = goal_arcs(checker, tips_mm(rollouts), env.heading[rollouts, :3],
                                           goals_mm[rollouts], kappa)
        for index in np.flatnonzero(valid if accept else np.zeros(0, bool)).tolist():
            rollout = int(rollouts[index])
            found[rollout] = np.vstack([pieces[:counts[rollout], rollout], closing[index][None, :]])
            status[rollout] = Rollout.SUCCESS
            alive[rollout] = False
            env.finished[rollout] = True        # the environment steps it no more
            if first_success_step is None:
                first_success_step = steps
        return within, valid, closing

    with torch.inference_mode():
        shortfall = arc_shortfalls(checker, *connect(np.arange(batch), accept=connect_at_insertion))
        while steps < env.max_steps and alive.any() and not past_drop(steps, first_success_step):
            running = np.flatnonzero(alive)
            before = env.position[running, :3].copy()
            starts_mm = tips_mm(running)
            headings = env.heading[running, :3].copy()
            actions = policy.act(env, running)
            _, _, terminated, truncated, _ = env.step(actions)
            steps += 1
            moved = np.any(env.position[running, :3] != before, axis=1)
            chosen = actions[running]
            bends = bend_directions(ndim, env.axes[chosen], headings)
            piece = pack_pieces(starts_mm, headings, bends, env.fractions[chosen] * kappa,
                                np.full(len(running), env.step_mm))
            pieces[counts[running[moved]], running[moved]] = piece[moved]
            counts[running[moved]] += 1
            after_step(status, alive, running, moved, terminated, truncated, connect)
    close_running(status, first_success_step)
    return status, steps, pieces, counts, shortfall


def _cover_device_cone(env, seed: int, kappa: float, first_reversed: int, entry_view, target_view,
                       chord_mm: np.ndarray) -> None:
    """Re-aim the last ``DEVICE_CONE_SHARE[ndim]`` of each kind of rollout (forward, reversed) between the
    training cone and the device's own single-arc cone, where that is wider.

    A single arc within kappa_max that joins points D apart leaves them at up to asin(kappa D / 2)
    from the chord: 64 degrees for a 0.03 mm^-1 device on a 60 mm chord, far beyond the 30-degree
    cone the policy was trained in. Those insertions are the device's to make; the goal connection
    tried before the first step takes the arc when it is clear, and the policy steers on otherwise.
    """
    batch, ndim = env.n_envs, env.ndim
    distance_mm = float(np.linalg.norm(chord_mm))
    cone = np.radians(env.config.heading_cone_deg)
    device_cone = float(np.arcsin(min(1.0, kappa * distance_mm / 2.0)))
    share = DEVICE_CONE_SHARE.get(ndim, 0.0)
    if device_cone <= cone or batch < 4 or distance_mm <= 0 or share <= 0:
        return
    rng = np.random.default_rng(seed + 104_729)
    groups = ((np.arange(1, first_reversed), chord_mm, entry_view, target_view),
              (np.arange(first_reversed + 1, batch), -chord_mm, target_view, entry_view))
    for rollouts, axis, start, goal in groups:
        chosen = rollouts[len(rollouts) - int(round(share * len(rollouts))):]
        if not len(chosen):
            continue
        angles = rng.uniform(cone, device_cone, len(chosen))
        # 2D: alternate sides of the chord; 3D: anywhere round it.
        azimuths = (np.where(np.arange(len(chosen)) % 2 == 0, 0.0, np.pi) if ndim == 2
                    else rng.uniform(0.0, 2.0 * np.pi, len(chosen)))
        headings = directions_around(axis, angles, azimuths, ndim == 2)
        env.set_states(chosen, 0, np.repeat(np.asarray(start)[None], len(chosen), 0),
                       np.repeat(np.asarray(goal)[None], len(chosen), 0), headings[:, :ndim])


