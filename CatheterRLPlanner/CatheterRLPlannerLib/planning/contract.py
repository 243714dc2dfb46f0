"""The planner contract every planner follows (after OMPL's problem / planner / status split).

* A :class:`PlanningProblem` is a grid, a start cell, a goal cell, the device (catheter), a budget
  and a seed.
* A :class:`Planner` is made by name from the registry (:mod:`.registry`) with options checked by
  name; ``prepare(grid)`` builds what it needs for one grid once, and ``solve(problem)`` plans one
  pair on it (calling ``prepare`` itself when the grid is new).
* ``solve`` returns a :class:`PlanResult`: a :class:`PlanStatus`, the human-readable reason beside
  it, waypoints in grid index space and RAS, the planner's exact curve when it has one
  (``trajectory_ras``: curvature-constrained planners), the wall time and planner statistics.
  ``EXACT_SOLUTION`` from ``solve`` means the planner reached the target by its own rule;
  :func:`.measure.plan_and_measure` then measures the curve and keeps it a success only when it is
  **feasible** for the problem's device (clearance >= radius everywhere, curvature <= kappa_max).
"""

from __future__ import annotations

import enum
import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from ..anatomy.grid import OccupancyGrid
from ..device import Device, default_device
from ..errors import PlannerInputError


class PlanStatus(str, enum.Enum):
    """How a plan ended (OMPL's ``PlannerStatus``, with this project's failure kinds)."""

    EXACT_SOLUTION = "exact_solution"   # a path from the entry to the target, valid by the planner's rule
    UNREACHABLE = "unreachable"         # proven: no admissible path joins the entry and the target
    TIMEOUT = "timeout"                 # the time, iteration, expansion or step budget ran out
    INFEASIBLE = "infeasible"           # the target was reached only by paths that break a constraint
    NO_SOLUTION = "no_solution"         # the planner stopped without a path, and without a proof
    INVALID_START = "invalid_start"     # the entry cannot start a plan (outside the grid or region, occupied)
    INVALID_GOAL = "invalid_goal"       # the target cannot end a plan (outside the grid, occupied)


# What a curvature-constrained planner optimises. "safest": the path keeping the most clearance from
# the no-go structures (beyond their margins) among those at most SAFEST_LENGTH_RATIO times as long
# as the shortest; "shortest": the shortest feasible path. A* and RRT* keep their own costs.
OBJECTIVES = ("safest", "shortest")
DEFAULT_OBJECTIVE = "safest"
SAFEST_LENGTH_RATIO = 1.2


class InvalidProblemError(PlannerInputError):
    """A problem that cannot be planned: its entry or target is outside the grid or occupied."""

    def __init__(self, message: str, role: str):
        super().__init__(message)
        self.role = role                # "entry", "target", "budget", "seed" or "device"


# Budgets beyond these are typos, not plans: an hour of planning, and an RRT* tree of ten million
# nodes (about 2 GB), which a 1 s budget never comes near (some 8 thousand iterations).
MAX_BUDGET_S = 3600.0
MAX_ITERATIONS = 10_000_000

@dataclass
class PlanningProblem:
    """One entry/target pair to plan on a grid (cells are grid indices).

    ``budget_s`` is a wall-time budget (None: the planner's default); ``max_iterations`` an
    iteration budget for sampling planners, which wins over time when set (and makes them
    deterministic for a seed). ``device`` is the catheter (None: the default preset with the grid's
    catheter diameter); its diameter must be the one the grid's margin was built for
    (``OccupancyGrid.with_catheter_radius`` re-margins a grid).
    """

    grid: OccupancyGrid
    start_cell: tuple[int, ...]
    goal_cell: tuple[int, ...]
    budget_s: float | None = None          # wall-time budget; None: the planner's default
    max_iterations: int | None = None      # iteration budget (sampling planners); wins over time when set
    seed: int = 0
    device: Device | None = None
    objective: str = DEFAULT_OBJECTIVE

    @classmethod
    def from_ras(cls, grid: OccupancyGrid, entry_ras, target_ras, budget_s: float | None = None,
                 max_iterations: int | None = None, seed: int = 0, device: Device | None = None,
                 objective: str = DEFAULT_OBJECTIVE, entry_region: bool = True) -> "PlanningProblem":
        """Checks both points: inside the grid (on the plane for a 2D map) and in free space, and the
        entry in the grid's entry region when it has one (``entry_region=False`` skips that check)."""
        cells = []
        for role, point in (("entry", entry_ras), ("target", target_ras)):
            try:
                cells.append(grid.ras_to_cell(point, role))
            except PlannerInputError as error:    # its own type, with the role it concerns
                error.role = role
                raise
        start, goal = cells
        if entry_region:
            check_entry_region(grid, entry_ras, start)
        return cls(grid=grid, start_cell=start, goal_cell=goal, budget_s=budget_s, max_iterations=max_iterations,
                   seed=seed, device=device, objective=objective)

    @property
    def safest(self) -> bool:
        return self.objective == "safest"

    @property
    def resolved_device(self) -> Device:
        """The problem's device, or the default preset with the grid's catheter diameter."""
        if self.device is not None:
            return self.device
        return default_device(diameter_mm=2.0 * self.grid.catheter_radius_mm)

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
        if self.objective not in OBJECTIVES:
            raise InvalidProblemError(f"the objective must be one of {', '.join(OBJECTIVES)}, got {self.objective!r}",
                                      "objective")
        if tuple(self.start_cell) == tuple(self.goal_cell):
            raise InvalidProblemError(f"the entry and the target are the same cell {tuple(self.start_cell)}; a path "
                                      "needs two points at least a voxel apart", "target")
        if self.budget_s is not None and not 0 < self.budget_s <= MAX_BUDGET_S:
            raise InvalidProblemError(f"the time budget must be in (0, {MAX_BUDGET_S:g}] s, got {self.budget_s} s",
                                      "budget")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or not 0 <= self.seed < 2 ** 32:
            raise InvalidProblemError(f"the seed must be an integer in [0, 2^32), got {self.seed}", "seed")
        if self.max_iterations is not None and not 1 <= self.max_iterations <= MAX_ITERATIONS:
            raise InvalidProblemError(f"the iteration budget must be in [1, {MAX_ITERATIONS:,}], got "
                                      f"{self.max_iterations}", "budget")
        if self.device is not None and abs(self.device.radius_mm - grid.catheter_radius_mm) > 1e-6:
            raise InvalidProblemError(f"the device '{self.device.name}' is {self.device.diameter_mm:g} mm thick but the "
                                      f"grid's margin is for {2 * grid.catheter_radius_mm:g} mm; re-margin the grid "
                                      "(OccupancyGrid.with_catheter_radius) or use the grid's diameter", "device")


def check_entry_region(grid: OccupancyGrid, entry_ras, cell) -> None:
    """Refuse an entry outside the grid's entry region (when it has one), naming the nearest valid entry."""
    from ..anatomy.regions import in_entry_region, nearest_entry_ras

    nearest = nearest_entry_ras(grid, entry_ras)
    if nearest is None or in_entry_region(grid, cell):
        return
    given = ", ".join(f"{float(v):.1f}" for v in np.asarray(entry_ras, float))
    point = ",".join(f"{v:.1f}" for v in nearest[0])
    raise InvalidProblemError(f"entry RAS {given} is outside the entry region (free voxels on the brain's convexity "
                              f"on the target's side); the nearest valid entry is {point}, {nearest[1]:.1f} mm away "
                              "('catheter-rl-planner info --grid DIR' lists the region)", "entry")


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
    # The planner's exact curve (M, 3) RAS, sampled densely, when it plans curves (arcs, lattice):
    # measured as it is, never smoothed. None: the shared conversion makes the curve from the waypoints.
    trajectory_ras: np.ndarray | None = None
    # Facts of the planner's own that go into the flat evaluation record (:meth:`.measure.MeasuredPlan.record`),
    # beside the metrics every planner has: GA3C's rollouts and what its path came from.
    record: dict = field(default_factory=dict)

    @property
    def success(self) -> bool:
        """Whether the plan holds a path (``status`` is EXACT_SOLUTION); after
        :func:`.measure.plan_and_measure`, a feasible one."""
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
                       stats: dict | None = None, trajectory_ras: np.ndarray | None = None) -> "PlanResult":
        """A successful result through these grid-index waypoints (and the exact curve, if any)."""
        waypoints_ijk = np.asarray(waypoints_ijk, dtype=float)
        return cls(planner=planner, status=PlanStatus.EXACT_SOLUTION, waypoints_ijk=waypoints_ijk,
                   waypoints_ras=grid.index_to_ras_points(waypoints_ijk), time_s=time_s, stats=stats or {},
                   trajectory_ras=None if trajectory_ras is None else np.asarray(trajectory_ras, float))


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
