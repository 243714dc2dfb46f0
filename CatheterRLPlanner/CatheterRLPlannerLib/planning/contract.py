"""The planner contract every planner follows (after OMPL's problem / planner / status split).

* A :class:`PlanningProblem` is a grid, a start cell, a goal cell, a budget and a seed.
* A :class:`Planner` is made by name from the registry (:mod:`.registry`) with options checked by
  name; ``prepare(grid)`` builds what it needs for one grid once, and ``solve(problem)`` plans one
  pair on it (calling ``prepare`` itself when the grid is new).
* ``solve`` returns a :class:`PlanResult`: a :class:`PlanStatus`, the human-readable reason beside
  it, waypoints in grid index space and RAS, the wall time and planner statistics.
"""

from __future__ import annotations

import enum
import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from ..anatomy.grid import OccupancyGrid
from ..errors import PlannerInputError


class PlanStatus(str, enum.Enum):
    """How a plan ended (OMPL's ``PlannerStatus``, with this project's failure kinds)."""

    EXACT_SOLUTION = "exact_solution"   # a path from the entry to the target, valid by the planner's rule
    UNREACHABLE = "unreachable"         # proven: no admissible path joins the entry and the target
    TIMEOUT = "timeout"                 # the time, iteration, expansion or step budget ran out
    INFEASIBLE = "infeasible"           # the target was reached only by paths that break a constraint
    NO_SOLUTION = "no_solution"         # the planner stopped without a path, and without a proof


class InvalidProblemError(PlannerInputError):
    """A problem that cannot be planned: its entry or target is outside the grid or occupied."""

    def __init__(self, message: str, role: str):
        super().__init__(message)
        self.role = role                # "entry", "target", "budget" or "seed"


@dataclass
class PlanningProblem:
    """One entry/target pair to plan on a grid (cells are grid indices).

    ``budget_s`` is a wall-time budget (None: the planner's default); ``max_iterations`` an
    iteration budget for sampling planners, which wins over time when set (and makes them
    deterministic for a seed).
    """

    grid: OccupancyGrid
    start_cell: tuple[int, ...]
    goal_cell: tuple[int, ...]
    budget_s: float | None = None          # wall-time budget; None: the planner's default
    max_iterations: int | None = None      # iteration budget (sampling planners); wins over time when set
    seed: int = 0

    @classmethod
    def from_ras(cls, grid: OccupancyGrid, entry_ras, target_ras, budget_s: float | None = None,
                 max_iterations: int | None = None, seed: int = 0) -> "PlanningProblem":
        """Checks both points: inside the grid (on the plane for a 2D map) and in free space."""
        start = grid.ras_to_cell(entry_ras, "entry")
        goal = grid.ras_to_cell(target_ras, "target")
        return cls(grid=grid, start_cell=start, goal_cell=goal, budget_s=budget_s, max_iterations=max_iterations,
                   seed=seed)

    def validate(self) -> None:
        """Raises :class:`InvalidProblemError` for an entry or target outside the grid or in an
        obstacle, and for a non-positive budget."""
        grid = self.grid
        for role, cell in (("entry", self.start_cell), ("target", self.goal_cell)):
            if len(cell) != grid.ndim:
                raise InvalidProblemError(f"{role} cell {cell} has {len(cell)} coordinates; the grid is {grid.ndim}D",
                                          role)
            if not all(0 <= c < n for c, n in zip(cell, grid.shape)):
                raise InvalidProblemError(f"{role} cell {cell} lies outside the grid {grid.shape}", role)
            if grid.occupancy[tuple(cell)]:
                raise InvalidProblemError(f"{role} cell {cell} is occupied ({grid.structure_at(tuple(cell))})", role)
        if self.budget_s is not None and not self.budget_s > 0:
            raise InvalidProblemError(f"the time budget must be positive, got {self.budget_s} s", "budget")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or not 0 <= self.seed < 2 ** 32:
            raise InvalidProblemError(f"the seed must be an integer in [0, 2^32), got {self.seed}", "seed")
        if self.max_iterations is not None and self.max_iterations < 1:
            raise InvalidProblemError(f"the iteration budget must be >= 1, got {self.max_iterations}", "budget")


@dataclass
class PlanResult:
    """What ``solve`` returns: the status and its reason, the path, the time and statistics."""

    planner: str
    status: PlanStatus
    waypoints_ijk: np.ndarray              # (N, ndim) grid indices (continuous for sampling planners)
    waypoints_ras: np.ndarray              # (N, 3) RAS mm
    time_s: float                          # the plan alone: preparation for the grid is not counted
    reason: str = ""                       # why it failed, in words; empty on success
    stats: dict = field(default_factory=dict)

    @property
    def success(self) -> bool:
        """Whether the planner returned a path (``status`` is EXACT_SOLUTION)."""
        return self.status is PlanStatus.EXACT_SOLUTION

    @classmethod
    def failure(cls, planner: str, grid: OccupancyGrid, status: PlanStatus, reason: str, time_s: float,
                stats: dict | None = None) -> "PlanResult":
        """A result without a path."""
        if status is PlanStatus.EXACT_SOLUTION:
            raise ValueError("a failure needs a failure status")
        return cls(planner=planner, status=status, waypoints_ijk=np.zeros((0, grid.ndim)),
                   waypoints_ras=np.zeros((0, 3)), time_s=time_s, reason=reason, stats=stats or {})

    @classmethod
    def from_waypoints(cls, planner: str, grid: OccupancyGrid, waypoints_ijk: np.ndarray, time_s: float,
                       stats: dict | None = None) -> "PlanResult":
        """A successful result through these grid-index waypoints."""
        waypoints_ijk = np.asarray(waypoints_ijk, dtype=float)
        return cls(planner=planner, status=PlanStatus.EXACT_SOLUTION, waypoints_ijk=waypoints_ijk,
                   waypoints_ras=grid.index_to_ras_points(waypoints_ijk), time_s=time_s, stats=stats or {})


class Planner(Protocol):
    """The planner contract: a name, ``prepare(grid)`` once per grid, ``solve(problem)`` per pair."""

    name: str

    def prepare(self, grid: OccupancyGrid) -> None:
        """Build what planning on ``grid`` needs (padded masks, models, environments), once."""

    def solve(self, problem: PlanningProblem) -> PlanResult:
        """Plan one pair; never raises for a pair that has no path (the status says so)."""


class Stopwatch:
    """Wall time since construction (``elapsed_s``)."""

    def __init__(self) -> None:
        self.started = time.perf_counter()

    @property
    def elapsed_s(self) -> float:
        return time.perf_counter() - self.started


class PreparedGrids:
    """A planner's per-grid preparation, kept for the grid it was made for (one grid at a time).

    ``get(grid, build)`` returns the prepared value of ``grid``, building it with ``build(grid)``
    only when the grid is new; the grid object itself is the key (held, so its id is never reused).
    """

    def __init__(self) -> None:
        self._grid = None
        self._value = None
        self.builds = 0

    def get(self, grid: OccupancyGrid, build):
        if self._grid is not grid:
            self._value = build(grid)
            self._grid = grid
            self.builds += 1
        return self._value


