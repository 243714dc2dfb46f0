"""GA3C as a planner: roll a trained policy out from the entry to the target.

Modes:

* ``greedy``: one rollout, the most probable admissible move at each step;
* ``best_of_k``: K stochastic rollouts in one batch (one forward pass per step for those still
  running), sampling at ``temperature`` with MC dropout at ``dropout``. Rollout 0 is the greedy
  rollout (no sampling, no dropout), so the greedy plan is always a candidate. Each rollout's
  randomness comes from the plan's seed and its own index, whatever the other rollouts do.
  Rollouts still running at 1.5 times the step count of the first successful one are dropped.

The LSTM state is carried from step to step. The parts, each readable on its own:

* :mod:`.ga3c_policy`: the rollouts' states and the network acting for a batch of them;
* :mod:`.ga3c_cells`: the paper's cell moves on the grid, with the A* fallback;
* :mod:`.ga3c_steering`: the steering action space, whose plans are feasible by construction
  (every step an arc within the device's κ_max, each rollout closed by one arc to its goal);
* :mod:`.ga3c_ramped`: steering a curvature that ramps at the device's bounded rate;
* :mod:`.ga3c_connections`: the goal arcs and the two-piece connections from the rollouts' trails;
* :mod:`.ga3c_insertions`: the re-aimed insertions, where no rollout found a path;
* :mod:`.ga3c_ranking`: which successful rollout becomes the plan.

This module holds the planner: its options, the model and the rollout environment (cached per
grid), the choice between the action spaces, and ``fallback="lattice"``: where GA3C finds no
path, the lattice planner plans and the stats say so.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..anatomy.grid import OccupancyGrid
from ..errors import InputReadError, PlannerInputError
from ..model.model_io import ACTION_SPACES, default_model_path, load_model
from ..prepared import PreparedGrids
from ..rl.env_base import EnvConfig
from ..rl.environments import make_env
from ..threads import apply_thread_policy
from .contract import PlanningProblem, PlanResult, Stopwatch
from .ga3c_cells import solve_cells, solve_cells_on_view
from .ga3c_policy import MAX_K, RolloutPolicy, default_batch
from .ga3c_ranking import rank_paths
from .ga3c_ramped import solve_ramped
from .ga3c_steering import solve_steering
from .lattice import LatticePlanner

MODES = ("greedy", "best_of_k")
# A grid whose voxels are at least this many times finer than the model's training maps is planned
# on its coarsened view (the 1 mm default grids for the 2 mm cohort models).
VIEW_MIN_FACTOR = 2
# Rollouts of best_of_k per (action space, dimension). A steering rollout's insertion heading is


@dataclass
class GA3CPlanner:
    """GA3C as a planner: rollouts of a trained policy from the entry to the target (module docstring).

    Options: ``model_path`` (default: the shipped model of the grid's dimension and
    ``action_space``), ``mode`` (``greedy`` or ``best_of_k``), ``k`` rollouts, sampling
    ``temperature`` and MC ``dropout``, ``max_steps``, ``loop_visits`` (cell moves),
    ``fallback`` (``"lattice"``, or ``"astar"`` for cell-move models), ``conversion`` for ranking
    cell-move rollouts, ``reversed_fraction``, ``reaim_insertions`` (steering; see
    :mod:`.ga3c_insertions`) and ``connect_at_insertion`` (steering: False keeps only paths with at
    least one policy step, an ablation of what the policy itself steers to). The catheter (its kappa_max and diameter) is the problem's device alone.
    """

    model_path: str | os.PathLike | None = None
    mode: str = "best_of_k"
    k: int | None = None                       # rollouts of best_of_k; default DEFAULT_K per action space, dim
    temperature: float = 1.0
    dropout: float = 0.1
    max_steps: int | None = None
    loop_visits: int = 4
    fallback: str | None = None
    conversion: str | None = None              # the trajectory conversion used to rank rollouts
    action_space: str | None = None            # which shipped model without model_path (default per dimension)
    reversed_fraction: float | None = None     # steering: share run target -> entry (DEFAULT_REVERSED_FRACTION)
    reaim_insertions: bool = True              # steering: search the insertions again where no rollout found a path
    connect_at_insertion: bool = True          # steering: try the goal connection before the policy's first step
    name: str = "ga3c"
    _cache: dict = field(default_factory=dict, repr=False)
    prepared: PreparedGrids = field(default_factory=PreparedGrids, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise PlannerInputError(f"GA3C mode must be one of {MODES}, got {self.mode!r}")
        if self.fallback not in (None, "astar", "lattice"):
            raise PlannerInputError(f"fallback must be 'lattice', 'astar' or none, got {self.fallback!r}")
        if self.k is not None and not 1 <= self.k <= MAX_K:
            raise PlannerInputError(f"k (GA3C's rollouts per plan) must be in [1, {MAX_K}], got {self.k}")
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

    def _prepare(self, grid: OccupancyGrid, ramped: bool = False):
        """:meth:`prepare` (for a device whose curvature ramps: its model), returning (network, the
        grid planned on, its coarsening factor)."""
        apply_thread_policy()
        network, card = self._network(grid.ndim, ramped)
        batch = default_batch(self, network.env_config.action_space, grid.ndim)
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

    def model_file(self, ndim: int, ramped: bool = False) -> Path:
        """The model this planner plans with: its ``model_path``, or the shipped one of the grid's
        dimension, the action space and whether the device's curvature ramps."""
        return Path(self.model_path) if self.model_path else default_model_path(ndim, self.action_space, ramped)

    def _network(self, ndim: int, ramped: bool = False):
        path = self.model_file(ndim, ramped)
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
        # Per model configuration too: a planner that prepared for a device whose curvature jumps may
        # plan next for one whose curvature ramps, with the other model and environment.
        key = ("env", id(grid), batch, repr(env_config))
        cached = self._cache.get(key)
        if cached is not None and cached[0] is grid:
            return cached[1]
        config = EnvConfig(**{**env_config.__dict__, "start_region": "free", "target_region": "free",
                              "max_steps": self.max_steps or env_config.max_steps})
        env = make_env([grid], batch, config, seed=0, auto_reset=False, regions=False)
        # One grid at a time, each model's environment kept.
        self._cache = {k: v for k, v in self._cache.items() if k[0] != "env" or k[1] == id(grid)}
        self._cache[key] = (grid, env)
        return env

    # --- planning ---------------------------------------------------------------------------------
    def solve(self, problem: PlanningProblem) -> PlanResult:
        """The best safe rollout of the plan; the status says why there is none.

        On a grid finer than the model's training maps the rollouts run on its model-resolution
        view (:meth:`_view`), and the path is mapped back, its ends moved onto the exact entry and
        target, and checked against the full-resolution grid itself.
        """
        problem.validate()
        ramped = problem.resolved_device.ramped
        network, view, factor = self._prepare(problem.grid, ramped)
        card = self._network(problem.grid.ndim, ramped)[1]
        clock = Stopwatch()
        if network.env_config.curvature_rate_range_per_mm2 is not None:
            result = solve_ramped(self, problem, network, card, view, factor, clock)
        elif network.env_config.action_space == "steer":
            result = solve_steering(self, problem, network, card, view, factor, clock)
        elif factor == 1:
            result = solve_cells(self, problem, network, clock)
        else:
            result = solve_cells_on_view(self, problem, network, view, factor, clock)
        result.record.update(_record_facts(result.stats))
        if not result.success and self.fallback == "lattice":
            fallback = self._lattice_fallback(problem, result, clock)
            fallback.record.update(result.record)
            return fallback
        return result

    def _lattice_fallback(self, problem: PlanningProblem, failed: PlanResult, clock: Stopwatch) -> PlanResult:
        """The lattice planner's plan where GA3C's rollouts found none; the stats say so."""
        lattice = self._cache.setdefault(("lattice",), LatticePlanner())
        result = lattice.solve(problem)
        stats = {**failed.stats, "fallback": "lattice" if result.success else None, "ga3c_failure": failed.reason,
                 "lattice": {"status": result.status.name.lower(), "time_s": result.time_s}}
        if not result.success:
            return PlanResult.failure(self.name, problem.grid, failed.status, f"{failed.reason}; the lattice "
                                      f"fallback found none either ({result.reason})", clock.elapsed_s, stats)
        return PlanResult.from_waypoints(self.name, problem.grid, result.waypoints_ijk, clock.elapsed_s,
                                         {**result.stats, **stats}, trajectory_ras=result.trajectory_ras)

    def _policy(self, network, batch: int, seed: int) -> RolloutPolicy:
        return RolloutPolicy(network, batch, self.temperature, self.dropout if batch > 1 else 0.0, seed)

    def rank(self, grid, paths: list[np.ndarray], kappa_max_per_mm: float, measured: dict | None = None) -> int | None:
        """The best cell-move path's index (:func:`.ga3c_ranking.rank_paths` with this planner's conversion)."""
        return rank_paths(grid, paths, kappa_max_per_mm, self.conversion, measured)


def _record_facts(stats: dict) -> dict:
    """GA3C's facts for the evaluation record: its action space and rollouts and, for a steering
    model, how many re-aimed insertion batches it drew, what its path came from, how many pieces the
    chosen curve has and (a ramped curvature) how many policy steps made it."""
    facts = {"action_space": stats.get("action_space"), "rollouts": stats.get("rollouts"),
             "reversed_rollouts": stats.get("reversed_rollouts", 0)}
    if "reaim_batches" in stats:
        facts.update(reaim_batches=stats["reaim_batches"], path_from=stats.get("path_from"),
                     chosen_pieces=stats.get("chosen_pieces"))
        if stats.get("curvature") == "ramped":
            facts.update(curvature="ramped", chosen_policy_steps=stats.get("chosen_policy_steps"))
    return facts
