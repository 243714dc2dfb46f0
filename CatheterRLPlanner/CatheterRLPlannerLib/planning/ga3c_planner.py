"""GA3C as a planner: roll a trained policy out from the entry to the target.

Modes:

* ``greedy``: one rollout, the most probable admissible move at each step;
* ``best_of_k``: K stochastic rollouts in one batch (one forward pass per step for those still
  running), sampling at ``temperature`` with MC dropout at ``dropout``; the successful rollouts are
  converted to curvilinear trajectories and ranked by the metrics (the smoothness index, then
  length), among those that keep the catheter's clearance: a reached target whose trajectory loses
  it is a failure, not a success. Rollout 0 is the greedy rollout (no sampling, no dropout), so
  the greedy plan is always a candidate. Each rollout's randomness comes from the plan's seed and
  its own index, whatever the other rollouts do. Rollouts still running at 1.5 times the step
  count of the first successful one are dropped (``DROP_AFTER_FIRST_SUCCESS``).

The LSTM state is carried from step to step. A rollout fails on the step limit, on a loop (a cell
visited ``loop_visits`` times), or on a collision (a move the environment refused). With
``fallback="astar"`` a failed plan is completed by A* from the rollout's closest approach to the
target, or replaced by A* entirely when that does not connect; the result says which.

A model trained in the steering action space (``action_space="steer"``, :mod:`..rl.steer_env`)
rolls out a continuous catheter tip instead: every step is a circular arc of bounded curvature,
and the path is the tip's positions, ending on the target. Rollout 0 is inserted straight at the
target; the other rollouts of ``best_of_k`` are inserted at headings drawn within the training
cone around it (the insertion direction is the planner's choice). A steering rollout fails on the
step limit or when no bend is admissible.

Steering rollouts can also run backwards: with ``reversed_fraction`` (default one half), that share
of the K rollouts starts at the target and steers to the entry, and its path is read in reverse.
Curvature and clearance do not depend on the direction a curve is traced, so a reversed path is
as valid a catheter trajectory as a forward one. It helps because the crowded end of a path is the
target's: a rollout that ends there must arrive at whatever heading it has, one that starts there
may leave at any heading in the cone. On the 2D leave-one-out pairs, 64 rollouts with half of them
reversed are smoother than 64 forward ones (README).

In 3D the forward and the reversed rollouts also meet (``meet``, ``DEFAULT_MEET``;
:mod:`.meetings`): a forward trail and a reversed trail that pass close to each other, heading
the same way, join into a path from the entry to the target, so that each rollout only has to go
about half of the way. Once enough pairs have met, their best joins are measured, and the
rollouts stop as soon as the best path so far keeps the catheter's clearance and is feasible
(smoothness index <= 1); otherwise they run on, meeting more and reaching their goals, and the
plan is the best of everything measured.
"""

from __future__ import annotations

import enum
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..anatomy.grid import OccupancyGrid
from ..errors import InputReadError, PlannerInputError
from ..model.model_io import ACTION_SPACES, default_model_path, load_model
from ..rl.env_base import EnvConfig
from ..rl.environments import make_env
from ..space.validity import polylines_keep_clearance
from ..threads import apply_thread_policy
from ..trajectory import DEFAULT_CONVERSION, DEFAULT_KAPPA_MAX_PER_MM, evaluate_paths
from .astar import AStarPlanner
from .contract import PlanningProblem, PlanResult, PlanStatus, Stopwatch
from .meetings import MeetingSearch, join_at_meeting

MODES = ("greedy", "best_of_k")
# A grid whose voxels are at least this many times finer than the model's training maps is planned
# on its coarsened view (the 1 mm default grids for the 2 mm cohort models).
VIEW_MIN_FACTOR = 2
# Rollouts of best_of_k per (action space, dimension). A steering rollout's insertion heading is
# part of the plan; 64 rollouts with half of them reversed are what make the plans smoother than
# RRT*'s on held-out patients, in 2D and 3D (README).
DEFAULT_K = {("grid", 2): 8, ("grid", 3): 8, ("steer", 2): 64, ("steer", 3): 64}
# The fraction of steering rollouts planned from the target back to the entry (see the module
# docstring): the crowded end of a path is near the target, and a rollout that starts there may
# leave it at any heading, where one that ends there must arrive at whatever heading it has.
DEFAULT_REVERSED_FRACTION = 0.5
# Rollouts still running at this multiple of the first success's step count are dropped: they only
# cost forward passes. The ranking never chose one that long: on 136 validation plans (10 pairs per
# patient with seed 9000 + patient, the fold models, 2D and 3D), the chosen rollout was at most 1.12
# times the shortest successful one in 3D, and beyond 1.5 times in one 2D plan of 69.
DROP_AFTER_FIRST_SUCCESS = 1.5
# Meeting rollouts (planning.meetings), per dimension: a forward and a reversed trail that pass
# within MEETING_GAP_VOXELS of each other with headings within MEETING_ANGLE_DEG make a path. Once
# MEETING_PAIRS pairs have met, the best MEETING_CANDIDATES joins are measured, and again after
# each MEETING_PAIRS more, until one is feasible (MEETING_FEASIBLE_INDEX). On 280
# validation plans in 3D (20 pairs per patient with seeds 8000 + and 9000 + patient, the fold
# models) this took 0.58 of the rollout steps, about half the time, for a median index of 0.52
# against 0.56 with the rollouts run to the end (upper quartiles 1.18 and 1.18). In 2D it made the
# upper quartile rougher (3.3 against 2.5 on 140 plans), so 2D plans run their rollouts to the end.
DEFAULT_MEET = {2: False, 3: True}
MEETING_GAP_VOXELS = 2.0
MEETING_ANGLE_DEG = 30.0
MEETING_PAIRS = 16
MEETING_CANDIDATES = 16
# The rollouts stop at a try whose best path so far is feasible (smoothness index <= 1: its
# curvature within the catheter's limit); a plan without one goes on meeting, and its rollouts
# reaching their goals. On the 280 validation plans, 72 % stopped at a try, the median plan's
# rollout steps did not change, and the upper quartile of the index fell from 1.18 to 1.08.
MEETING_FEASIBLE_INDEX = 1.0


class Rollout(enum.Enum):
    """How one rollout of a plan stands or ended."""

    RUNNING = enum.auto()
    SUCCESS = enum.auto()               # reached the target
    INADMISSIBLE_MOVE = enum.auto()     # cell moves: the policy chose a move the environment refused
    LOOP = enum.auto()                  # cell moves: a cell visited loop_visits times
    DEAD_END = enum.auto()              # steering: no admissible bend
    STEP_LIMIT = enum.auto()
    DROPPED = enum.auto()               # still running at DROP_AFTER_FIRST_SUCCESS x the first success's steps
    STOPPED = enum.auto()               # the plan was made of meeting rollouts before this one ended
    NO_SAFE_LANDING = enum.auto()       # steering: reached, but no landing on the target keeps the clearance
    UNSAFE = enum.auto()                # reached, but its measured trajectory loses the clearance

    @property
    def reached(self) -> bool:
        return self in (Rollout.SUCCESS, Rollout.NO_SAFE_LANDING, Rollout.UNSAFE)

    def reason(self, max_steps: int, loop_visits: int) -> str:
        """The rollout's end in words (a plan's ``reason`` is its first rollout's)."""
        return {Rollout.RUNNING: "running", Rollout.SUCCESS: "success",
                Rollout.INADMISSIBLE_MOVE: "collision: the policy chose an inadmissible move",
                Rollout.LOOP: f"loop: a cell visited {loop_visits} times",
                Rollout.DEAD_END: "collision: no admissible bend (a dead end)",
                Rollout.STEP_LIMIT: f"step limit: {max_steps} steps without reaching the target",
                Rollout.DROPPED: f"dropped: {DROP_AFTER_FIRST_SUCCESS} times as long as the first successful rollout",
                Rollout.STOPPED: "stopped: the plan was made of meeting rollouts",
                Rollout.NO_SAFE_LANDING: "collision: no landing on the target keeps the catheter's clearance",
                Rollout.UNSAFE: "collision: the reached trajectory loses the catheter's clearance"}[self]


@dataclass
class GA3CPlanner:
    """GA3C as a planner: rollouts of a trained policy from the entry to the target (module docstring).

    Options: ``model_path`` (default: the shipped model of the grid's dimension and
    ``action_space``), ``mode`` (``greedy`` or ``best_of_k``), ``k`` rollouts, sampling
    ``temperature`` and MC ``dropout``, ``max_steps``, ``loop_visits`` (cell moves),
    ``fallback="astar"``, ``kappa_max_per_mm`` and ``conversion`` for ranking, ``landing_mm``,
    ``reversed_fraction`` and ``meet`` (steering).
    """

    model_path: str | os.PathLike | None = None
    mode: str = "best_of_k"
    k: int | None = None                       # rollouts of best_of_k; default DEFAULT_K per action space, dim
    temperature: float = 1.0
    dropout: float = 0.1
    max_steps: int | None = None
    loop_visits: int = 4
    fallback: str | None = None
    kappa_max_per_mm: float | None = None
    conversion: str | None = None              # the trajectory conversion used to rank rollouts
    action_space: str | None = None            # which shipped model without model_path (default per dimension)
    landing_mm: float = 20.0                   # steering: the tip's last miss of the target is spread over this
    reversed_fraction: float | None = None     # steering: share run target -> entry (DEFAULT_REVERSED_FRACTION)
    meet: bool | None = None                   # steering: join meeting forward and reversed rollouts (DEFAULT_MEET)
    name: str = "ga3c"
    _cache: dict = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise PlannerInputError(f"GA3C mode must be one of {MODES}, got {self.mode!r}")
        if self.fallback not in (None, "astar"):
            raise PlannerInputError(f"fallback must be 'astar' or none, got {self.fallback!r}")
        if self.k is not None and self.k < 1:
            raise PlannerInputError(f"k must be >= 1, got {self.k}")
        if not 0.0 <= self.dropout < 1.0:
            raise PlannerInputError(f"the MC-dropout rate must be in [0, 1), got {self.dropout}")
        if not self.temperature > 0:
            raise PlannerInputError(f"the sampling temperature must be positive, got {self.temperature}")
        if self.reversed_fraction is not None and not 0.0 <= self.reversed_fraction <= 1.0:
            raise PlannerInputError(f"the fraction of reversed rollouts must be in [0, 1], got {self.reversed_fraction}")
        if self.action_space not in (None,) + ACTION_SPACES:
            raise PlannerInputError(f"the GA3C action space must be one of {ACTION_SPACES}, got {self.action_space!r}")

    # --- model and environment (cached per grid) -----------------------------------------------
    def prepare(self, grid: OccupancyGrid) -> None:
        """Load the model of the grid's dimension and pack the grid (or its model-resolution view) into
        a rollout environment (and choose this process's threads, once: :mod:`..threads`)."""
        self._prepare(grid)

    def _prepare(self, grid: OccupancyGrid):
        """:meth:`prepare`, returning (network, the grid planned on, its coarsening factor)."""
        apply_thread_policy()
        network, card = self._network(grid.ndim)
        batch = 1 if self.mode == "greedy" else (self.k or DEFAULT_K[network.env_config.action_space, grid.ndim])
        view, factor = self._view(grid, card)
        self._environment(view, network.env_config, batch)
        return network, view, factor

    def _view(self, grid: OccupancyGrid, card: dict) -> tuple[OccupancyGrid, int]:
        """The grid as the model saw its training maps: a finer grid is coarsened by the whole factor
        that brings its voxels nearest the model's training spacing (``VIEW_MIN_FACTOR`` at least),
        conservatively (:meth:`OccupancyGrid.coarsened`); (the grid itself, 1) otherwise."""
        config = card.get("config", {})
        if config.get("map_source") != "cohort":
            return grid, 1
        factor = int(round(float(config.get("grid_spacing_mm", 0)) / float(np.mean(grid.spacing_mm))))
        if factor < VIEW_MIN_FACTOR:
            return grid, 1
        key = ("view", id(grid), factor)
        cached = self._cache.get(key)
        if cached is None or cached[0] is not grid:
            self._cache = {k: v for k, v in self._cache.items() if k[0] != "view"}
            cached = self._cache[key] = (grid, grid.coarsened(factor))
        return cached[1], factor

    def _network(self, ndim: int):
        path = Path(self.model_path) if self.model_path else default_model_path(ndim, self.action_space)
        key = ("model", str(path))
        if key not in self._cache:
            if not path.exists():
                raise InputReadError(f"GA3C model '{path}' does not exist; train one with 'catheter-rl-planner "
                                     "train' or pass --model")
            with torch.random.fork_rng(devices=[]):      # building the network draws random weights
                network, card = load_model(path)
            if network.env_config.ndim != ndim:
                raise PlannerInputError(f"model '{path}' is a {network.env_config.ndim}D model; the grid is {ndim}D")
            self._cache[key] = (network, card)
        return self._cache[key]

    def _environment(self, grid, env_config, batch: int):
        key = ("env", id(grid), batch)
        cached = self._cache.get(key)
        if cached is not None and cached[0] is grid:
            return cached[1]
        config = EnvConfig(**{**env_config.__dict__, "start_region": "free", "target_region": "free",
                              "max_steps": self.max_steps or env_config.max_steps})
        env = make_env([grid], batch, config, seed=0, auto_reset=False, regions=False)
        self._cache = {k: v for k, v in self._cache.items() if k[0] != "env"}   # one grid at a time
        self._cache[key] = (grid, env)
        return env

    # --- planning ---------------------------------------------------------------------------------
    def solve(self, problem: PlanningProblem) -> PlanResult:
        """The best safe rollout (or meeting) of the plan; the status says why there is none.

        On a grid finer than the model's training maps the rollouts run on its model-resolution
        view (:meth:`_view`), and the path is mapped back, its ends moved onto the exact entry and
        target, and checked against the full-resolution grid itself.
        """
        problem.validate()
        network, view, factor = self._prepare(problem.grid)
        clock = Stopwatch()
        if factor == 1:
            return self._solve(problem, network, clock)
        start = _nearest_free_view_cell(view, factor, problem.start_cell)
        goal = _nearest_free_view_cell(view, factor, problem.goal_cell)
        if start is None or goal is None or start == goal:
            # The conservative view closes this end: plan at full resolution instead.
            result = self._solve(problem, network, clock)
            result.stats["planning_view"] = {"factor": 1, "reason": "an end is closed in the coarser view"}
            return result
        coarse = self._solve(PlanningProblem(view, start, goal, seed=problem.seed, device=problem.device), network,
                             clock)
        view_stats = {"factor": factor, "spacing_mm": [float(v) for v in view.spacing_mm]}
        if not coarse.success:
            return PlanResult.failure(self.name, problem.grid, coarse.status, coarse.reason, clock.elapsed_s,
                                      {**coarse.stats, "planning_view": view_stats})
        fine = coarse.waypoints_ijk * factor + (factor - 1) / 2.0
        fine = _moved_ends(fine, np.asarray(problem.start_cell, float), np.asarray(problem.goal_cell, float),
                           problem.grid.spacing_mm, self.landing_mm)
        stats = {**coarse.stats, "planning_view": view_stats}
        if not polylines_keep_clearance(problem.grid, [fine])[0]:
            return PlanResult.failure(self.name, problem.grid, PlanStatus.INFEASIBLE,
                                      "the path planned on the model-resolution view loses the catheter's clearance "
                                      "on the full-resolution grid", clock.elapsed_s, stats)
        return PlanResult.from_waypoints(self.name, problem.grid, fine, clock.elapsed_s, stats)

    def _policy(self, network, batch: int, seed: int) -> "RolloutPolicy":
        return RolloutPolicy(network, batch, self.temperature, self.dropout if batch > 1 else 0.0, seed)

    def _solve(self, problem: PlanningProblem, network, clock: Stopwatch) -> PlanResult:
        grid = problem.grid
        batch = 1 if self.mode == "greedy" else (self.k or DEFAULT_K[network.env_config.action_space, grid.ndim])
        env = self._environment(grid, network.env_config, batch)
        if network.env_config.action_space == "steer":
            return self._solve_steering(problem, network, env, batch, clock)
        for rollout in range(batch):
            env.set_state(rollout, 0, problem.start_cell, problem.goal_cell)
        policy = self._policy(network, batch, int(problem.seed))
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
                if _past_drop(steps, first_success_step):
                    break
                actions = policy.act(env, _running(status))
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
                        if count >= self.loop_visits:
                            status[rollout] = Rollout.LOOP
        _close_running(status, first_success_step)
        cells = self._unflatten_trails(env, np.stack(trail), ends)
        return self._finish(problem, [np.asarray(path, float) for path in cells], status, steps, clock, "grid",
                            max_steps=max_steps)

    def _finish(self, problem: PlanningProblem, paths: list[np.ndarray], status: list[Rollout], steps: int,
                clock: Stopwatch, action_space: str, max_steps: int, meetings: list | None = None,
                measured: dict | None = None) -> PlanResult:
        """Rank the successful rollouts (and the paths of meeting rollouts), or report the failure
        (and fall back when asked)."""
        grid = problem.grid
        stats = {"mode": self.mode, "action_space": action_space, "rollouts": len(paths), "steps": steps,
                 "successful_rollouts": sum(s is Rollout.SUCCESS for s in status), "fallback": None,
                 "model": str(self.model_path or default_model_path(grid.ndim, self.action_space))}
        successes = [r for r in range(len(paths)) if status[r] is Rollout.SUCCESS]
        meetings = meetings or []
        candidates = [paths[r] for r in successes] + [path for _, path in meetings]
        if candidates:
            best = self.rank(grid, candidates, measured, self._kappa(problem))
            if best is not None:
                if best < len(successes):
                    stats["chosen_rollout"] = successes[best]
                else:
                    forward, backward, forward_steps, backward_steps = meetings[best - len(successes)][0]
                    stats["chosen_meeting"] = {"forward_rollout": forward, "reversed_rollout": backward,
                                               "forward_steps": forward_steps, "reversed_steps": backward_steps}
                return PlanResult.from_waypoints(self.name, grid, candidates[best], clock.elapsed_s, stats)
            for rollout in successes:
                status[rollout] = Rollout.UNSAFE
        reasons = [state.reason(max_steps, self.loop_visits) for state in status]
        reason = reasons[0]
        stats["failure_reasons"] = sorted(set(reasons))
        if self.fallback == "astar":
            return self._fallback(problem, paths, reason, clock, stats)
        if any(state.reached for state in status):
            plan_status = PlanStatus.INFEASIBLE
        elif all(state is Rollout.STEP_LIMIT for state in status):
            plan_status = PlanStatus.TIMEOUT
        else:
            plan_status = PlanStatus.NO_SOLUTION
        return PlanResult.failure(self.name, grid, plan_status, reason, clock.elapsed_s, stats)

    def _solve_steering(self, problem: PlanningProblem, network, env, batch: int, clock: Stopwatch) -> PlanResult:
        """Rollouts in the bounded-curvature steering MDP (rl.steer_env): continuous tips, arcs."""
        grid = problem.grid
        ndim = grid.ndim
        start = np.asarray(problem.start_cell, float)
        goal = np.asarray(problem.goal_cell, float)
        # Forward rollouts go from the entry to the target, reversed ones (the last of the batch)
        # from the target to the entry. The first of each kind starts straight at its goal, the
        # others at headings within the training cone: the heading is the planner's choice.
        fraction = DEFAULT_REVERSED_FRACTION if self.reversed_fraction is None else self.reversed_fraction
        reversed_count = int(round(fraction * batch)) if batch > 1 else 0
        first_reversed = batch - reversed_count
        is_reversed = np.arange(batch) >= first_reversed
        env.set_states(range(batch), 0, np.where(is_reversed[:, None], goal, start),
                       np.where(is_reversed[:, None], start, goal))
        env.draw_headings([r for r in range(batch) if r not in (0, first_reversed)], int(problem.seed))
        policy = self._policy(network, batch, int(problem.seed))
        voxel_mm = float(np.mean(grid.spacing_mm))
        trails = MeetingSearch(batch, first_reversed, env.max_steps, grid.spacing_mm, MEETING_GAP_VOXELS * voxel_mm,
                               MEETING_ANGLE_DEG, DEFAULT_MEET[ndim] if self.meet is None else self.meet)
        trails.record(0, env.position[:, :ndim], env.heading[:, :ndim], np.ones(batch, bool))
        status = [Rollout.RUNNING] * batch
        ends = [0] * batch
        steps = 0
        first_success_step = None
        # A small batch has fewer pairs than MEETING_PAIRS: it tries once all of its pairs have met.
        meeting_pairs = min(MEETING_PAIRS, first_reversed * reversed_count)
        next_meeting_try = meeting_pairs
        met: dict = {}                       # meeting -> joined path (None when unsafe), of every try
        stopped = False
        measured: dict = {}
        alive = np.ones(batch, bool)                # the rollouts whose status is "running"
        with torch.inference_mode():
            while steps < env.max_steps and alive.any():
                if _past_drop(steps, first_success_step):
                    break
                running = np.flatnonzero(alive)
                actions = policy.act(env, running)
                _, _, terminated, truncated, _ = env.step(actions)
                steps += 1
                moved = alive.copy()
                for rollout in running.tolist():
                    ends[rollout] = steps
                for rollout in running[terminated[running] | truncated[running]].tolist():
                    alive[rollout] = False
                    if terminated[rollout]:
                        status[rollout] = Rollout.SUCCESS
                        if first_success_step is None:
                            first_success_step = steps
                    elif steps >= env.max_steps:
                        # A steering episode ends unreached at the step limit or at a dead end.
                        status[rollout] = Rollout.STEP_LIMIT
                    else:
                        status[rollout] = Rollout.DEAD_END
                        ends[rollout] = steps - 1
                        moved[rollout] = False          # its tip did not move: the trail ends before
                trails.record(steps, env.position[:, :ndim], env.heading[:, :ndim], moved)
                if trails.find_meetings and trails.pairs >= next_meeting_try and alive.any():
                    met.update(self.meeting_paths(grid, trails, met))
                    if self._feasible_among(grid, [path for path in met.values() if path is not None], measured,
                                            self._kappa(problem)):
                        stopped = True
                        break
                    next_meeting_try = trails.pairs + meeting_pairs
        if stopped:
            for rollout in np.flatnonzero(alive).tolist():
                status[rollout] = Rollout.STOPPED
        _close_running(status, first_success_step)
        reached = [r for r in range(batch) if status[r] is Rollout.SUCCESS]
        landings = dict(zip(reached, land_on_targets(
            grid, [trails.positions[:ends[r] + 1, r] for r in reached],
            [start if is_reversed[r] else goal for r in reached], self.landing_mm)))
        paths = []
        for rollout in range(batch):
            landed = landings.get(rollout)
            if rollout in landings and landed is None:
                status[rollout] = Rollout.NO_SAFE_LANDING
            if landed is not None:
                paths.append(landed[::-1].copy() if is_reversed[rollout] else landed)
            elif is_reversed[rollout]:
                # A failed reversed rollout is no prefix from the entry: the fallback gets the entry.
                paths.append(start[None, :].copy())
            else:
                paths.append(trails.positions[:ends[rollout] + 1, rollout].copy())
        meetings = [(meeting, path) for meeting, path in met.items() if path is not None]
        result = self._finish(problem, paths, status, steps, clock, "steer", env.max_steps, meetings=meetings,
                              measured=measured)
        result.stats["reversed_rollouts"] = reversed_count
        result.stats["meeting_pairs"] = trails.pairs if trails.find_meetings else None
        if "chosen_rollout" in result.stats:
            result.stats["chosen_reversed"] = bool(is_reversed[result.stats["chosen_rollout"]])
        return result

    def _kappa(self, problem: PlanningProblem) -> float:
        """The curvature limit rollouts are ranked by: the option, else the problem's device."""
        if self.kappa_max_per_mm is not None:
            return float(self.kappa_max_per_mm)
        return problem.resolved_device.kappa_max_per_mm

    def _feasible_among(self, grid, paths: list[np.ndarray], measured: dict, kappa: float) -> bool:
        """Whether the best of these paths keeps the clearance and is feasible: its smoothness
        index at most MEETING_FEASIBLE_INDEX (measurements kept in ``measured``)."""
        best = self.rank(grid, paths, measured, kappa) if paths else None
        if best is None:
            return False
        return measured[_signature(paths[best])][0] <= MEETING_FEASIBLE_INDEX

    def meeting_paths(self, grid, trails: MeetingSearch, tried=()) -> dict:
        """The best ``MEETING_CANDIDATES`` meetings not in ``tried``, joined: meeting -> path, or
        None where the join loses the catheter's clearance (checked as the landing is: every tenth
        of a voxel). A meeting's join never changes, so an earlier try's need not be redone."""
        joined = [(meeting, *join_at_meeting(trails.trail(meeting[0]), trails.trail(meeting[1]), meeting[2],
                                             meeting[3], grid.spacing_mm, self.landing_mm))
                  for meeting in trails.best(MEETING_CANDIDATES) if meeting not in tried]
        safe = polylines_keep_clearance(grid, [moved for _, _, moved in joined])
        return {meeting: path if ok else None for (meeting, path, _), ok in zip(joined, safe)}

    @staticmethod
    def _unflatten_trails(env, trail: np.ndarray, ends: list[int]) -> list[list[tuple]]:
        """(steps + 1, K) flat padded indices -> per rollout the list of grid cells it visited."""
        ijk = env.maps.cells_of(0, trail)                                        # (S, K, ndim)
        return [[tuple(int(v) for v in ijk[t, r]) for t in range(ends[r] + 1)] for r in range(trail.shape[1])]

    def rank(self, grid, paths: list[np.ndarray], measured: dict | None = None,
             kappa_max_per_mm: float | None = None) -> int | None:
        """The best path's index: smoothest, then shortest, among those whose measured trajectory
        keeps the catheter's clearance (None when none does: a success must be a safe one).
        ``measured`` keeps each path's measurement (None when unsafe) for a later ranking."""
        kappa = kappa_max_per_mm if kappa_max_per_mm is not None else (self.kappa_max_per_mm or DEFAULT_KAPPA_MAX_PER_MM)
        conversion = self.conversion or DEFAULT_CONVERSION
        measured = {} if measured is None else measured
        # A confident policy repeats itself: measure each distinct path once, all in one batch.
        signatures = [_signature(path) for path in paths]
        unmeasured = {signature: path for signature, path in zip(signatures, paths) if signature not in measured}
        evaluated = evaluate_paths([grid.index_to_ras_points(path) for path in unmeasured.values()], grid,
                                   kappa_max_per_mm=kappa, conversion=conversion)
        for signature, (_, metrics) in zip(unmeasured, evaluated):
            measured[signature] = (metrics.smoothness_index, metrics.length_mm) if metrics.collision_free else None
        safe = [i for i in range(len(paths)) if measured[signatures[i]] is not None]
        if not safe:
            return None
        return int(min(safe, key=lambda i: measured[signatures[i]]))

    def _fallback(self, problem, cells, reason, clock, stats) -> PlanResult:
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
                return PlanResult.failure(self.name, grid, replacement.status, replacement.reason, clock.elapsed_s,
                                          stats)
            path = replacement.waypoints_ijk
            stats["fallback"] = "astar-replaced"
        return PlanResult.from_waypoints(self.name, grid, path, clock.elapsed_s, stats)


class RolloutPolicy:
    """The network acting for a batch of rollouts, one forward pass per step for those still running.

    * Only running rollouts are computed; an ended rollout's row is skipped, not recomputed.
    * Each step draws every rollout's randomness (its Gumbel noise for sampling at the temperature,
      its MC-dropout mask), running or not, from one stream seeded by the plan: a rollout's
      choices depend on the seed and its index, never on which other rollouts have ended.
    * Rollout 0 is the greedy one: the most probable move, without dropout.
    * A patch is a function of the cell and the target (the environment's ``patch_keys``), and the
      rollouts of a plan keep meeting in the same cells: each distinct patch goes through the
      convolutions once per plan (:meth:`ActorCritic.encode_patch`), and only the small recurrent
      part runs per rollout and step.
    """

    def __init__(self, network, batch: int, temperature: float, dropout: float, seed: int):
        self.network = network
        self.batch = batch
        self.temperature = temperature
        self.dropout = dropout
        self.rng = np.random.default_rng(seed)
        self.h = np.zeros((batch, network.lstm_size), np.float32)         # LSTM state per rollout
        self.c = np.zeros((batch, network.lstm_size), np.float32)
        self.encoding_rows: dict[int, int] = {}
        self.encodings = np.empty((4 * batch, network.fc.out_features), np.float32)

    def act(self, env, running: np.ndarray) -> np.ndarray:
        """(K,) actions; those of rollouts not in ``running`` are 0 (and unused)."""
        gumbel = self.rng.gumbel(size=(self.batch, env.action_count))
        keep = None
        if self.dropout > 0:
            draws = self.rng.random((self.batch, self.encodings.shape[1]), dtype=np.float32)
            keep = (draws[running] >= self.dropout) * np.float32(1.0 / (1.0 - self.dropout))
            if running[0] == 0:
                keep[0] = 1.0
        logits, _, (h, c) = self.network.step_encoded(
            torch.from_numpy(self._encodings(env, running)), torch.from_numpy(env.vector[running]),
            torch.from_numpy(env.action_mask[running]),
            (torch.from_numpy(self.h[running]), torch.from_numpy(self.c[running])),
            keep=None if keep is None else torch.from_numpy(keep))
        self.h[running], self.c[running] = h.numpy(), c.numpy()
        logits = logits.numpy()
        chosen = np.argmax(logits, axis=1)
        if self.batch > 1:
            sampled = np.argmax(logits / self.temperature + gumbel[running], axis=1)
            chosen = np.where(running == 0, chosen, sampled)
        actions = np.zeros(self.batch, np.int64)
        actions[running] = chosen
        return actions

    def _encodings(self, env, running: np.ndarray) -> np.ndarray:
        """(R, fc) encodings of the running rollouts' patches, computing only those not seen before."""
        rows = np.empty(len(running), np.int64)
        fresh = []
        for index, key in enumerate(env.patch_keys()[running].tolist()):
            row = self.encoding_rows.get(key)
            if row is None:
                row = self.encoding_rows[key] = len(self.encoding_rows)
                fresh.append(index)
            rows[index] = row
        if fresh:
            count = len(self.encoding_rows)
            if count > len(self.encodings):
                self.encodings = np.concatenate([self.encodings, np.empty_like(self.encodings)])
            self.encodings[count - len(fresh):count] = self.network.encode_patch(
                torch.from_numpy(env.patch[running[fresh]])).numpy()
        return self.encodings[rows]


def _signature(path: np.ndarray) -> bytes:
    return np.ascontiguousarray(path, float).tobytes()


def _past_drop(steps: int, first_success_step: int | None) -> bool:
    """Whether the rollouts still running are to be dropped (see ``DROP_AFTER_FIRST_SUCCESS``)."""
    return first_success_step is not None and steps >= DROP_AFTER_FIRST_SUCCESS * first_success_step


def _running(status: list[Rollout]) -> np.ndarray:
    return np.asarray([r for r, state in enumerate(status) if state is Rollout.RUNNING], np.int64)


def _close_running(status: list[Rollout], first_success_step: int | None) -> None:
    """Rollouts still running when the loop ended: at the step limit, or dropped for length."""
    for rollout, state in enumerate(status):
        if state is Rollout.RUNNING:
            status[rollout] = Rollout.STEP_LIMIT if first_success_step is None else Rollout.DROPPED


def _nearest_free_view_cell(view: OccupancyGrid, factor: int, cell) -> tuple[int, ...] | None:
    """The free view cell holding a full-resolution cell, or else the free one among its neighbours
    whose centre is nearest it (the conservative view can close a cell next to an obstacle)."""
    from itertools import product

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


def _moved_ends(path: np.ndarray, start: np.ndarray, goal: np.ndarray, spacing_mm: np.ndarray,
                landing_mm: float) -> np.ndarray:
    """The path with its ends moved exactly onto ``start`` and ``goal`` (grid indices), each miss
    spread over the first and last ``landing_mm`` with a smoothstep weight (as a landing is)."""
    path = np.asarray(path, float).copy()
    if len(path) < 2:
        return np.vstack([start, goal])
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0) * spacing_mm, axis=1))])
    span = max(min(landing_mm, arc[-1] / 2), 1e-9)
    for miss, fraction in ((start - path[0], np.clip(1.0 - arc / span, 0.0, 1.0)),
                           (goal - path[-1], np.clip((arc - (arc[-1] - span)) / span, 0.0, 1.0))):
        weight = fraction * fraction * (3.0 - 2.0 * fraction)
        path += weight[:, None] * miss
    path[0], path[-1] = start, goal
    return path


def land_on_target(grid, tip_path: np.ndarray, goal: np.ndarray, landing_mm: float) -> np.ndarray | None:
    """:func:`land_on_targets` of one path."""
    return land_on_targets(grid, [tip_path], [goal], landing_mm)[0]


def land_on_targets(grid, tip_paths: list[np.ndarray], goals: list[np.ndarray],
                     landing_mm: float) -> list[np.ndarray | None]:
    """Successful steering paths, each ending exactly on its target, or None where no landing is safe.

    The tip's last step passed within the goal radius of the target: the path is cut at the
    closest point of that step, and the remaining miss (at most the goal radius) is spread over the
    last ``landing_mm`` of the path with a smoothstep weight, so that ending on the target adds a
    curvature of about 6 miss / landing^2 instead of a kink. When the shifted curve would lose the
    catheter's clearance anywhere along it (checked every tenth of a voxel, not only at its
    points), the path instead joins the target straight from the tip's last position; when that
    loses it too, there is no safe landing. All paths' checks run in one batch.
    """
    spacing = grid.spacing_mm
    landed, changed = [], []
    for tip_path, goal in zip(tip_paths, goals):
        before, after = tip_path[-2], tip_path[-1]
        chord = (after - before) * spacing
        t = float(np.clip(np.dot((goal - before) * spacing, chord) / max(np.dot(chord, chord), 1e-12), 0.0, 1.0))
        path = np.vstack([tip_path[:-1], before + t * (after - before)])
        miss = goal - path[-1]
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0) * spacing, axis=1))])
        fraction = np.clip((arc - (arc[-1] - landing_mm)) / landing_mm, 0.0, 1.0) if landing_mm > 0 else arc * 0
        weight = fraction * fraction * (3.0 - 2.0 * fraction)
        weight[-1] = 1.0
        landed.append(path + weight[:, None] * miss)
        # Only the stretch from the last unmoved point on changed; the tip's arcs before it are safe.
        changed.append(landed[-1][max(int(np.argmax(weight > 0)) - 1, 0):])
    results: list[np.ndarray | None] = [None] * len(tip_paths)
    retry = []
    for index, safe in enumerate(polylines_keep_clearance(grid, changed)):
        if safe:
            results[index] = landed[index]
        else:
            retry.append(index)
    joins = [np.vstack([tip_paths[index][-2], goals[index]]) for index in retry]
    for index, safe in zip(retry, polylines_keep_clearance(grid, joins)):
        if safe:
            results[index] = np.vstack([tip_paths[index][:-1], goals[index]])
    return results
