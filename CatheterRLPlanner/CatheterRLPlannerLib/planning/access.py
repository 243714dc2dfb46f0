"""Where to enter: every entry candidate of a grid scored for one target.

For each free voxel of the grid's entry region, :func:`access_map` plans to the target with the
fast curvature-constrained planner (``arcs``, in :data:`STAGES`: coarse single arcs, then its
default single arcs, then its whole family, each only where the previous found nothing),
optionally completed by a fallback planner, and measures the plan as every front end does
(:func:`.measure.plan_and_measure`): an entry is **reachable** when the plan is feasible for the
device, which happens exactly when the whole arcs family (or the fallback) finds a feasible path;
its score is the minimum no-go clearance (beyond the margins, the brain boundary left out) of the
path the first successful stage returns (its shortest), with its length beside it.

This module is the algorithm (:class:`AccessSearch`, any subset of the entries at a time); the
application floor (:mod:`..accessibility`) runs it in worker processes and writes its files.

The fallback is off by default: on the 140 leave-one-out pairs, neither GA3C nor the lattice found
a feasible path in 3D where ``arcs`` found none (``arcs`` solved all 119 pairs the lattice oracle
solved); in 2D the lattice added 2 pairs to ``arcs``'s 66 and GA3C 1, and GA3C costs some 60 ms an
entry, 10 times ``arcs``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..anatomy.grid import OccupancyGrid
from ..device import Device
from ..errors import PlannerInputError
from .contract import PlanningProblem
from ..space.validity import clearance_along
from .measure import plan_and_measure
from .registry import make_planner

FALLBACKS = ("lattice", "ga3c")
# The staged search: each entry takes the first stage that finds a feasible path, so it is reached
# exactly when the whole arcs family reaches it; the cheap coarse stage reaches most entries. The
# last stage leaves out the single arcs the one before has just found blocked (the whole family's
# shortest valid curve is then one of its two-arc curves, so the result is the same). The stages'
# times and counts are in docs/benchmarks.md ("The accessibility map").
STAGES = (("arcs, coarse single", {"two_arcs": False, "heading_levels": 16, "bend_planes": 24}),
          ("arcs, single", {"two_arcs": False}),
          ("arcs", {"single_arcs": False}))


@dataclass
class AccessMap:
    """Per entry cell (N, ndim): reachable, the best feasible path's minimum clearance and length
    (NaN where unreachable), and the planner that found it ('' where none did)."""

    entry_cells: np.ndarray
    reachable: np.ndarray
    min_clearance_mm: np.ndarray
    length_mm: np.ndarray
    planner: list
    target_cell: tuple
    time_s: float
    workers: int
    stats: dict = field(default_factory=dict)
    entry_ras: np.ndarray | None = None     # the entry cells' centres, RAS mm (N, 3)
    mean_clearance_mm: np.ndarray | None = None     # the path's mean no-go clearance: breaks ties

    def volume(self, shape, values: np.ndarray, outside: float = -1.0, unreachable: float = 0.0) -> np.ndarray:
        """A float32 volume of ``values`` at the entry cells, ``unreachable`` at unreachable entries
        and ``outside`` everywhere else."""
        volume = np.full(shape, outside, np.float32)
        cells = tuple(self.entry_cells.T)
        volume[cells] = np.where(self.reachable, values, unreachable).astype(np.float32)
        return volume

    def summary(self) -> dict:
        reachable = self.reachable
        # Safest first: the largest smallest no-go clearance (to 0.1 mm), then the largest mean.
        low = np.where(reachable, np.round(self.min_clearance_mm, 1), -np.inf)
        mean = (np.where(reachable, self.mean_clearance_mm, -np.inf) if self.mean_clearance_mm is not None
                else np.zeros(len(reachable)))
        best = np.lexsort((-mean, -low))[:10]
        return {"entries": int(len(reachable)), "reachable": int(reachable.sum()),
                "target_cell": [int(v) for v in self.target_cell], "time_s": self.time_s, "workers": self.workers,
                "min_clearance_mm_median_of_reachable": (float(np.median(self.min_clearance_mm[reachable]))
                                                         if reachable.any() else None),
                "best_entries": [{"cell": [int(v) for v in self.entry_cells[i]],
                                  **({"entry_ras": [round(float(v), 2) for v in self.entry_ras[i]]}
                                     if self.entry_ras is not None else {}),
                                  "min_clearance_mm": float(self.min_clearance_mm[i]),
                                  **({"mean_clearance_mm": round(float(self.mean_clearance_mm[i]), 3)}
                                     if self.mean_clearance_mm is not None else {}),
                                  "length_mm": float(self.length_mm[i]), "planner": self.planner[i]}
                                 for i in best if reachable[i]], **self.stats}


class AccessSearch:
    """The access map's search for one grid and target, prepared once: :meth:`plan` plans any
    subset of the entry candidates, :meth:`collect` makes the map of the rows. Raises
    ``InvalidProblemError`` for a target outside the grid or occupied, and
    :class:`PlannerInputError` for an empty entry region or an unknown fallback."""

    def __init__(self, grid: OccupancyGrid, target_cell, device: Device | None = None, fallback: str | None = None):
        if fallback is not None and fallback not in FALLBACKS:
            raise PlannerInputError(f"the access map's fallback must be one of {', '.join(FALLBACKS)}, got "
                                    f"{fallback!r}")
        entries = np.argwhere(grid.masks.get("entry", np.zeros(grid.shape, bool)) & grid.free)
        if not len(entries):
            raise PlannerInputError("the grid has no free entry candidate (its entry region is empty); rebuild it "
                                    "with a thinner catheter or check the brain mask")
        target_cell = tuple(int(v) for v in target_cell)
        # Checks the target (and the device against the grid) once, with the first entry.
        PlanningProblem(grid, tuple(int(v) for v in entries[0]), target_cell, device=device).validate()
        self.planners = [make_planner("arcs", **options) for _, options in STAGES] + ([make_planner(fallback)]
                                                                                       if fallback else [])
        # The arcs stages check curves on the same arrays: one preparation per grid (and per raised
        # grid of an exact margin check) serves them all.
        shared = self.planners[0].prepared
        for planner in self.planners[1:len(STAGES)]:
            planner.prepared = shared
        for planner in self.planners:
            planner.prepare(grid)
        self.grid, self.target_cell, self.device, self.entries = grid, target_cell, device, entries
        self.stages = [name for name, _ in STAGES] + ([fallback] if fallback else [])
        self.entry_ras = grid.index_to_ras_points(entries)

    def plan(self, indices: np.ndarray) -> list:
        """(index, reachable, min no-go clearance, length, stage, mean no-go clearance) of each entry."""
        rows = []
        for index in indices:
            entry = tuple(int(v) for v in self.entries[index])
            found = (False, np.nan, np.nan, "", np.nan)
            for stage, planner in zip(self.stages, self.planners):
                # An entry's score is its shortest path's (the objective only changes which path is drawn).
                measured = plan_and_measure(planner, PlanningProblem(self.grid, entry, self.target_cell,
                                                                     device=self.device, seed=int(index),
                                                                     objective="shortest"))
                if measured.result.success:
                    # Scored by the no-go clearance: the clearance map's minimum is the brain boundary's
                    # at the entry for most paths, the same for every entry.
                    nogo = clearance_along(self.grid, measured.trajectory_ras, nogo=True)
                    found = (True, float(nogo.min()), measured.metrics.length_mm, stage, float(nogo.mean()))
                    break
            rows.append((int(index),) + found)
        return rows

    def collect(self, rows: list, time_s: float, workers: int) -> AccessMap:
        """The map of every entry's row (in any order)."""
        rows = sorted(rows)
        return AccessMap(entry_cells=self.entries, reachable=np.array([r[1] for r in rows], bool),
                         min_clearance_mm=np.array([r[2] for r in rows], float),
                         length_mm=np.array([r[3] for r in rows], float), planner=[r[4] for r in rows],
                         mean_clearance_mm=np.array([r[5] for r in rows], float),
                         target_cell=self.target_cell, time_s=time_s, workers=workers,
                         stats={"stages": self.stages}, entry_ras=self.entry_ras)


__all__ = ["AccessMap", "AccessSearch", "FALLBACKS", "STAGES"]
