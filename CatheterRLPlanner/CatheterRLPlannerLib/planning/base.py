"""The one small interface every planner shares (after OMPL's problem/planner/result split).

A :class:`PlanningProblem` is a grid, a start cell, a goal cell, a budget and a seed. A planner's
``solve(problem)`` returns a :class:`PlanResult`: waypoints in grid index space and RAS, success,
the failure reason, wall time, and planner statistics.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np

from ..anatomy.grid import OccupancyGrid
from ..errors import PlannerInputError


@dataclass
class PlanningProblem:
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
        grid = self.grid
        for role, cell in (("entry", self.start_cell), ("target", self.goal_cell)):
            if len(cell) != grid.ndim:
                raise PlannerInputError(f"{role} cell {cell} has {len(cell)} coordinates; the grid is {grid.ndim}D")
            if not all(0 <= c < n for c, n in zip(cell, grid.shape)):
                raise PlannerInputError(f"{role} cell {cell} lies outside the grid {grid.shape}")
            if grid.occupancy[tuple(cell)]:
                raise PlannerInputError(f"{role} cell {cell} is occupied ({grid.structure_at(tuple(cell))})")
        if self.budget_s is not None and not self.budget_s > 0:
            raise PlannerInputError(f"the time budget must be positive, got {self.budget_s} s")
        if self.max_iterations is not None and self.max_iterations < 1:
            raise PlannerInputError(f"the iteration budget must be >= 1, got {self.max_iterations}")


@dataclass
class PlanResult:
    planner: str
    success: bool
    waypoints_ijk: np.ndarray              # (N, ndim) grid indices (continuous for sampling planners)
    waypoints_ras: np.ndarray              # (N, 3) RAS mm
    time_s: float
    reason: str = ""                       # why it failed; empty on success
    stats: dict = field(default_factory=dict)

    @classmethod
    def failure(cls, planner: str, grid: OccupancyGrid, reason: str, time_s: float, stats: dict | None = None
                ) -> "PlanResult":
        return cls(planner=planner, success=False, waypoints_ijk=np.zeros((0, grid.ndim)),
                   waypoints_ras=np.zeros((0, 3)), time_s=time_s, reason=reason, stats=stats or {})

    @classmethod
    def from_waypoints(cls, planner: str, grid: OccupancyGrid, waypoints_ijk: np.ndarray, time_s: float,
                       stats: dict | None = None) -> "PlanResult":
        waypoints_ijk = np.asarray(waypoints_ijk, dtype=float)
        return cls(planner=planner, success=True, waypoints_ijk=waypoints_ijk,
                   waypoints_ras=grid.index_to_ras_points(waypoints_ijk), time_s=time_s, stats=stats or {})


class Planner(Protocol):
    name: str

    def solve(self, problem: PlanningProblem) -> PlanResult: ...


_REGISTRY: dict[str, Callable[..., Planner]] = {}


def register_planner(name: str):
    def decorate(factory):
        _REGISTRY[name] = factory
        return factory
    return decorate


def planner_names() -> list[str]:
    _load_builtin_planners()
    return sorted(_REGISTRY)


def make_planner(name: str, **options) -> Planner:
    """A planner by name (``astar``, ``rrtstar``, ...) with its options."""
    _load_builtin_planners()
    if name not in _REGISTRY:
        raise PlannerInputError(f"unknown planner '{name}'; choose one of {', '.join(sorted(_REGISTRY))}")
    try:
        return _REGISTRY[name](**options)
    except TypeError as error:
        if "unexpected keyword argument" not in str(error):
            raise
        unknown = str(error).split("unexpected keyword argument")[-1].strip()
        raise PlannerInputError(f"planner '{name}' has no option {unknown}; check its spelling against the "
                                "planner's documentation") from None


def _load_builtin_planners() -> None:
    from . import astar, ga3c_planner, rrtstar  # noqa: F401  (each registers itself on import)


class Stopwatch:
    def __init__(self) -> None:
        self.started = time.perf_counter()

    @property
    def elapsed_s(self) -> float:
        return time.perf_counter() - self.started


def padded_free_grid(grid: OccupancyGrid) -> tuple[np.ndarray, np.ndarray, tuple[int, ...]]:
    """The free mask padded by one occupied cell on every side, flattened, with its strides and shape.

    The compiled planners index it with ``(cell + 1) @ strides`` and never need a bounds check.
    """
    padded = np.pad(grid.free, 1, constant_values=False).astype(np.uint8)
    shape = padded.shape
    strides = np.array([int(np.prod(shape[axis + 1:])) for axis in range(grid.ndim)], dtype=np.int64)
    return padded.ravel(), strides, shape


def move_box_offsets(moves: np.ndarray, strides: np.ndarray) -> np.ndarray:
    """(moves, 2**ndim - 1) flat offsets of the cells a unit move sweeps: every cell of its box.

    A diagonal move is admissible only when the cells beside it are free too; otherwise the
    catheter would squeeze through the corner where two obstacle cells touch. Rows are padded by
    repeating the move itself, so a kernel can check every column.
    """
    ndim = moves.shape[1]
    width = 2 ** ndim - 1
    table = np.empty((len(moves), width), dtype=np.int64)
    for row, move in enumerate(moves):
        partial = {tuple(int(m) * ((bits >> axis) & 1) for axis, m in enumerate(move))
                   for bits in range(1, 2 ** ndim)}
        offsets = sorted(int(np.dot(p, strides)) for p in partial if any(p))
        table[row] = offsets + [int(np.dot(move, strides))] * (width - len(offsets))
    return table


def connectivity_labels(free: np.ndarray) -> np.ndarray:
    """Components of free cells joined by admissible grid moves.

    Under the box rule a diagonal move needs its side cells free, so its cells are also joined
    face to face: the components are the face-connected (4/6-connected) ones.
    """
    from scipy import ndimage

    labels, _ = ndimage.label(free, structure=ndimage.generate_binary_structure(free.ndim, 1))
    return labels


def cells_connected(grid: OccupancyGrid, a: tuple[int, ...], b: tuple[int, ...]) -> bool:
    """Whether two free cells are joined by admissible grid moves through free cells."""
    labels = connectivity_labels(grid.free)
    return bool(labels[tuple(a)] != 0 and labels[tuple(a)] == labels[tuple(b)])
