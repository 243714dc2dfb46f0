"""GA3C's rollouts for a device whose curvature ramps at a bounded rate: the policy steers the curvature.

A model trained in :mod:`..rl.ramped_env` aims the tip's curvature; it moves there at the device's
rate. Its plans are **feasible by construction** for such a device: every step is the lattice's
ramped primitive (|dk/ds| <= rate, |k| <= κ_max), and after every step each rollout tries the ramped
connection from its tip, with the curvature it has, to the target
(:func:`..space.ramps.connect_profiles`); when that connection keeps the clearance on the user's
grid, the rollout ends with a path, its profile of curvature continuous from the entry's 0.

All rollouts go forward, from the straight entry to the target: the curve must leave the entry
straight, which a rollout started at the target would have to meet exactly. Rollout 0 is inserted
straight at the target, the others at headings within the training cone. Where no rollout finds a
path, the insertions are searched again (:func:`.ga3c_insertions.reaim_insertions`) by the
clearance shortfall of each insertion's own ramped connection. The plan is the best path
(:func:`.ga3c_ranking.best_curve`), and its result carries the exact curvature profile for the
steering export, as the lattice's does.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..anatomy.grid import OccupancyGrid
from ..errors import PlannerInputError
from ..rl.ramped_env import CONNECTION_PIECES, ramped_steps
from ..space.curves import PIECE_WIDTH, CurveChecker
from ..space.ramps import (CONNECTION_KNOTS, PRIMITIVE_KNOTS, PROFILE_WIDTH, RAMP_SUB_MM, connect_profiles, entry_state,
                           straight_entry_cells_mm)
from .arcs import curve_result
from .contract import PlanningProblem, PlanResult, Stopwatch
from .ga3c_connections import chain_shortfalls
from .ga3c_insertions import REAIM_STREAM, first_spread, reaim_insertions
from .ga3c_policy import Rollout, after_step, check_model_device, close_running, default_batch, past_drop, plan_status
from .ga3c_ranking import best_curve
from .ga3c_steering import rollout_view



class RampedTips:
    """The rollouts' tips in the user's grid's mm frame: state (p, t, u, v), curvature, depth, and
    each one's trail of pieces and profile knots since the entry (the straight entry first)."""

    def __init__(self, entry_mm: np.ndarray, headings: np.ndarray, straight_mm: float, planar: bool):
        batch = len(headings)
        self.planar = planar
        self.states = np.zeros((batch, 12))
        for r in range(batch):
            entry_state(entry_mm + straight_mm * headings[r], headings[r], planar, self.states[r])
        self.frames = self.states.copy()                # the frame each rollout started with
        self.curvature = np.zeros((batch, 2))
        self.depth = np.full(batch, float(straight_mm))
        straight = np.zeros((1, PIECE_WIDTH))
        self.pieces = []
        self.knots = []
        for r in range(batch):
            straight[0, :3], straight[0, 3:6], straight[0, 10] = entry_mm, headings[r], straight_mm
            self.pieces.append([straight.copy()] if straight_mm > 0 else [])
            self.knots.append([np.array([[0.0, 0.0, 0.0]])] + ([np.array([[straight_mm, 0.0, 0.0]])]
                                                               if straight_mm > 0 else []))

    def step(self, rollouts: np.ndarray, actions: np.ndarray, env, kappa: float, rate: float) -> np.ndarray:
        """Advance the rollouts as the environment did; returns which of them moved."""
        width = int(math.ceil(env.step_mm / RAMP_SUB_MM)) + 3
        knots = np.zeros((len(rollouts), PRIMITIVE_KNOTS, PROFILE_WIDTH))
        pieces = np.zeros((len(rollouts), width, PIECE_WIDTH))
        counts = np.zeros(len(rollouts), np.int64)
        states, curvature, depth = self.states[rollouts], self.curvature[rollouts], self.depth[rollouts]
        ramped_steps(states, curvature, depth, actions, env.fractions, env.axes, env.ndim, kappa, rate, env.step_mm,
                     RAMP_SUB_MM, knots, pieces, counts)
        moved = counts > 0
        self.states[rollouts[moved]], self.curvature[rollouts[moved]] = states[moved], curvature[moved]
        self.depth[rollouts[moved]] = depth[moved]
        for index in np.flatnonzero(moved).tolist():
            self.pieces[rollouts[index]].append(pieces[index, :counts[index]])
            self.knots[rollouts[index]].append(knots[index, 1:])
        return moved

    def connections(self, rollouts: np.ndarray, goal_mm: np.ndarray, kappa: float, rate: float):
        """The ramped connection from each tip to the goal: (within κ_max, pieces (N, W, PIECE_WIDTH),
        their counts, knots (N, 5, PROFILE_WIDTH), their counts)."""
        knots = np.zeros((len(rollouts), CONNECTION_KNOTS, PROFILE_WIDTH))
        knot_counts = np.zeros(len(rollouts), np.int64)
        pieces = np.empty((len(rollouts), CONNECTION_PIECES, PIECE_WIDTH))
        counts = np.zeros(len(rollouts), np.int64)
        connect_profiles(self.states[rollouts], self.curvature[rollouts], self.depth[rollouts], goal_mm, rate, kappa,
                         self.planar, RAMP_SUB_MM, knots, knot_counts, pieces, counts)
        width = max(1, int(counts.max(initial=0)))
        return counts > 0, pieces[:, :width], counts, knots, knot_counts

    def path(self, rollout: int, pieces: np.ndarray, knots: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The rollout's chain from the entry with ``pieces`` (its connection) last, and its profile knots."""
        chain = np.vstack(self.pieces[rollout] + [pieces]) if self.pieces[rollout] else pieces
        return chain, np.vstack(self.knots[rollout] + [knots[1:]])


def solve_ramped(planner, problem: PlanningProblem, network, card: dict, view: OccupancyGrid, factor: int,
                 clock: Stopwatch) -> PlanResult:
    """Rollouts in the ramped steering MDP (module docstring), feasible by construction."""
    grid = problem.grid
    ndim = grid.ndim
    planar = ndim == 2
    if planner.fallback == "astar":
        raise PlannerInputError("the A* fallback completes cell-move rollouts; a steering model's fallback is "
                                "'lattice' (A*'s cell paths exceed the curvature limit and its rate)")
    device = problem.resolved_device
    kappa = check_model_device(card, device, planner.model_file(ndim, device.ramped))
    rate = float(device.rate_per_mm2)
    straight = straight_entry_cells_mm(device)
    batch = default_batch(planner, "steer", ndim)
    checker = planner.prepared.get(grid, CurveChecker)
    env, view, factor, frame = rollout_view(planner, problem, network, view, factor, batch)
    entry_mm, target_mm = checker.cell_to_mm(problem.start_cell), checker.cell_to_mm(problem.goal_cell)
    env.set_kappa(kappa)
    env.set_rate(rate)
    env.start_depth_mm = straight
    env.set_states(range(batch), 0, np.repeat(frame.to_view(entry_mm)[None], batch, 0),
                   np.repeat(frame.to_view(target_mm)[None], batch, 0))
    env.draw_headings(range(1, batch), int(problem.seed))
    insertions = env.heading[:, :3].copy()
    if straight > 0:       # the tips start where the straight entry ends
        env.set_states(range(batch), 0, frame.to_view(entry_mm + straight * insertions),
                       np.repeat(frame.to_view(target_mm)[None], batch, 0), insertions[:, :ndim])
    tips = RampedTips(entry_mm, insertions, straight, planar)
    found: dict[int, np.ndarray] = {}
    profiles: dict[int, np.ndarray] = {}
    policy = planner._policy(network, batch, int(problem.seed))
    status, steps, shortfall = _roll_out(env, policy, checker, tips, target_mm, kappa, rate, found, profiles,
                                         planner.connect_at_insertion)
    path_from, search = "rollouts", None
    if not found and batch > 1 and planner.reaim_insertions:
        chord_mm = float(np.linalg.norm(target_mm - entry_mm))
        spread = first_spread(network.env_config.heading_cone_deg, kappa, chord_mm)
        rng = np.random.default_rng([int(problem.seed), REAIM_STREAM])

        def connect(headings):
            fresh = RampedTips(entry_mm, headings, straight, planar)
            within, pieces, counts, knots, knot_counts = fresh.connections(np.arange(batch), target_mm, kappa, rate)
            if straight > 0:
                pieces = np.concatenate([np.stack([fresh.pieces[r][0] for r in range(batch)]), pieces], axis=1)
                counts = np.where(within, counts + 1, 0)
            valid = np.zeros(batch, bool)
            valid[within] = checker.valid_each(pieces[within], counts[within])
            return within, valid, pieces, counts

        search = reaim_insertions(checker, insertions, shortfall, (np.arange(batch),), np.repeat(entry_mm[None], batch, 0),
                                  np.repeat(target_mm[None], batch, 0), kappa, spread, rng, planar=planar,
                                  connect=connect)
        for rollout, chain in search.found.items():
            found[rollout] = chain
            status[rollout] = Rollout.SUCCESS
            path_from = "re-aimed insertion"
    stats = {"mode": planner.mode, "action_space": "steer", "curvature": "ramped", "rollouts": batch, "steps": steps,
             "reversed_rollouts": 0, "kappa_max_per_mm": kappa, "curvature_rate_per_mm2": rate, "fallback": None,
             "model": str(planner.model_file(ndim, True)),
             "planning_view": {"factor": factor, "spacing_mm": [float(v) for v in view.spacing_mm]},
             "successful_rollouts": len(found), "connection": "ramped",
             "reaim_batches": 0 if search is None else search.batches,
             "insertion_shortfall_mm2": [float(shortfall.min())] + ([] if search is None else search.best_mm2)}
    chosen, best = best_curve(checker, problem, found, np.zeros(batch, bool))
    if found:
        stats["path_from"] = path_from
    if best is not None:
        knots = profiles.get(chosen)
        start = tips.frames[chosen]
        if knots is None:          # a re-aimed insertion: its one connection from the straight entry
            fresh = RampedTips(entry_mm, best[:1, 3:6], straight, planar)
            _, pieces, counts, connection, connection_counts = fresh.connections(np.arange(1), target_mm, kappa, rate)
            start, knots = fresh.frames[0], fresh.path(0, pieces[0, :counts[0]], connection[0, :connection_counts[0]])[1]
        profile = {"depth_mm": knots[:, 0], "k1_per_mm": knots[:, 1], "k2_per_mm": knots[:, 2],
                   "u_mm": start[6:9].copy(), "v_mm": start[9:12].copy()}
        # 0 policy steps: the connection from the insertion, planned before the policy's first step.
        policy_steps = len(tips.knots[chosen]) - 1 - int(straight > 0) if chosen in profiles else 0
        stats.update(chosen_rollout=chosen, chosen_reversed=False, chosen_policy_steps=policy_steps,
                     chosen_pieces=len(found[chosen]))
        return curve_result(planner.name, checker, best, clock, stats, profile=profile)
    for rollout in found:
        status[rollout] = Rollout.UNSAFE
    reasons = [state.reason(env.max_steps, planner.loop_visits) for state in status]
    stats["failure_reasons"] = sorted(set(reasons))
    return PlanResult.failure(planner.name, grid, plan_status(status), reasons[0], clock.elapsed_s, stats)


def _roll_out(env, policy, checker: CurveChecker, tips: RampedTips, target_mm: np.ndarray, kappa: float, rate: float,
              found: dict, profiles: dict, connect_at_insertion: bool = True):
    """The batch's rollouts, trying each tip's ramped connection after every step; a rollout whose
    connection is valid adds its chain to ``found`` and its profile knots to ``profiles``.

    Returns (status per rollout, steps, (K,) the clearance shortfall of each insertion's own connection)."""
    batch = env.n_envs
    status = [Rollout.RUNNING] * batch
    alive = np.ones(batch, bool)
    steps = 0
    first_success_step = None

    def connect(rollouts: np.ndarray, accept: bool = True) -> np.ndarray:
        # The connection is checked here, the whole chain when the plan is chosen (best_curve): the
        # trail kept the clearance on the environment's grid, the user's or its conservative view.
        nonlocal first_success_step
        within, pieces, counts, knots, knot_counts = tips.connections(rollouts, target_mm, kappa, rate)
        valid = np.zeros(len(rollouts), bool)
        valid[within] = checker.valid_each(pieces[within], counts[within])
        for index in np.flatnonzero(valid if accept else np.zeros(0, bool)).tolist():
            rollout = int(rollouts[index])
            found[rollout], profiles[rollout] = tips.path(rollout, pieces[index, :counts[index]],
                                                          knots[index, :knot_counts[index]])
            status[rollout] = Rollout.SUCCESS
            alive[rollout] = False
            env.finished[rollout] = True
            if first_success_step is None:
                first_success_step = steps
        return chain_shortfalls(checker, within, valid, pieces, counts)

    with torch.inference_mode():
        shortfall = connect(np.arange(batch), accept=connect_at_insertion)
        while steps < env.max_steps and alive.any() and not past_drop(steps, first_success_step):
            running = np.flatnonzero(alive)
            before = env.position[running, :3].copy()
            actions = policy.act(env, running)
            _, _, terminated, truncated, _ = env.step(actions)
            steps += 1
            # The environment refuses a step that loses the clearance on its grid; the tips follow it.
            moved = np.any(env.position[running, :3] != before, axis=1)
            moved[moved] = tips.step(running[moved], actions[running[moved]], env, kappa, rate)
            after_step(status, alive, running, moved, terminated, truncated, connect)
    close_running(status, first_success_step)
    return status, steps, shortfall

