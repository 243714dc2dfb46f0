"""Where to enter: every entry candidate of a grid scored for one target.

For each free voxel of the grid's entry region, :func:`access_map` plans to the target with the
fast curvature-constrained planner (``arcs``, in :data:`STAGES`: coarse single arcs, then its
default single arcs, then its whole family, each only where the previous found nothing),
optionally completed by a fallback planner, and measures the plan as every front end does
(:func:`.measure.plan_and_measure`): an entry is **reachable** when the plan is feasible for the
device, which happens exactly when the whole arcs family (or the fallback) finds a feasible path;
its score is the minimum no-go clearance (beyond the margins, the brain boundary left out) of the
path the first successful stage returns (its shortest), with its length beside it.

The fallback is off by default: on the 140 leave-one-out pairs, neither GA3C nor the lattice found
a feasible path in 3D where ``arcs`` found none (``arcs`` solved all 119 pairs the lattice oracle
solved); in 2D the lattice added 2 pairs to ``arcs``'s 66 and GA3C 1, and GA3C costs some 60 ms an
entry, 10 times ``arcs``. Entries are planned in worker processes (one per core the thread policy grants),
each with the grid prepared once.
"""

from __future__ import annotations

import multiprocessing
import os
from dataclasses import dataclass, field

import numpy as np

from ..anatomy.grid import OccupancyGrid
from ..device import Device
from ..errors import PlannerInputError
from .contract import PlanningProblem, Stopwatch
from ..space.validity import clearance_along
from .measure import plan_and_measure
from .registry import make_planner

FALLBACKS = ("lattice", "ga3c")
# The staged search: each entry takes the first stage that finds a feasible path, so it is reached
# exactly when the whole arcs family reaches it. Measured on a fifth of patient 7's entry region
# (2245 candidates, 2 mm): coarse single arcs (16 angles x 24 planes) took 1.0 s and reached 1929,
# the default single arcs (48 x 72) 5.3 s and 1968, the whole family 10.0 s and 1976. The last stage
# leaves out the single arcs the one before it has just found blocked: the whole family's shortest
# valid curve is then one of its two-arc curves, so the result is the same, and an unreachable entry
# (a third of the demo's) costs 6.9 ms instead of 10.3 (300 of its entries, one process). With the
# compiled candidates and the checks' hint it costs 3.0 ms in all three stages, and a
# reachable one 0.36 ms.
STAGES = (("arcs, coarse single", {"two_arcs": False, "heading_levels": 16, "bend_planes": 24}),
          ("arcs, single", {"two_arcs": False}),
          ("arcs", {"single_arcs": False}))
_CHUNK = 128
# What a forked worker plans with: set in the parent before the pool starts, inherited by fork.
_WORK: dict = {}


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


def _plan_entries(indices: np.ndarray) -> list:
    grid, target, device, planners = _WORK["grid"], _WORK["target"], _WORK["device"], _WORK["planners"]
    rows = []
    for index in indices:
        entry = tuple(int(v) for v in _WORK["entries"][index])
        found = (False, np.nan, np.nan, "", np.nan)
        for stage, planner in zip(_WORK["stages"], planners):
            # An entry's score is its shortest path's (the objective only changes which path is drawn).
            measured = plan_and_measure(planner, PlanningProblem(grid, entry, target, device=device, seed=int(index),
                                                                 objective="shortest"))
            if measured.result.success:
                # Scored by the no-go clearance: the clearance map's minimum is the brain boundary's
                # at the entry for most paths, the same for every entry.
                nogo = clearance_along(grid, measured.trajectory_ras, nogo=True)
                found = (True, float(nogo.min()), measured.metrics.length_mm, stage, float(nogo.mean()))
                break
        rows.append((int(index),) + found)
    return rows


def access_map(grid: OccupancyGrid, target_cell, device: Device | None = None, fallback: str | None = None,
               workers: int | None = None, progress=None) -> AccessMap:
    """Score every entry candidate of ``grid`` for ``target_cell`` (see the module docstring).

    ``progress(done, total)`` is called as chunks finish. Raises ``InvalidProblemError`` for a
    target outside the grid or occupied, and :class:`PlannerInputError` for an empty entry region
    or an unknown fallback.
    """
    return start_access_map(grid, target_cell, device, fallback, workers).result(progress)


class PendingAccessMap:
    """An access map whose entries are being planned in worker processes (:func:`start_access_map`):
    the caller can do other work meanwhile, then :meth:`result` waits for the map."""

    def __init__(self, grid: OccupancyGrid, target_cell: tuple, device: Device | None, fallback: str | None,
                 workers: int) -> None:
        entries = np.argwhere(grid.masks.get("entry", np.zeros(grid.shape, bool)) & grid.free)
        if not len(entries):
            raise PlannerInputError("the grid has no free entry candidate (its entry region is empty); rebuild it "
                                    "with a thinner catheter or check the brain mask")
        # Checks the target (and the device against the grid) once, with the first entry.
        PlanningProblem(grid, tuple(int(v) for v in entries[0]), target_cell, device=device).validate()
        planners = [make_planner("arcs", **options) for _, options in STAGES] + ([make_planner(fallback)]
                                                                                  if fallback else [])
        for planner in planners:
            planner.prepare(grid)
        self.entries, self.target_cell, self.workers = entries, target_cell, workers
        self._entry_ras = grid.index_to_ras_points(entries)
        self._stages = [name for name, _ in STAGES] + ([fallback] if fallback else [])
        self._clock = Stopwatch()
        self._chunks = [np.arange(start, min(start + _CHUNK, len(entries))) for start in range(0, len(entries), _CHUNK)]
        _WORK.update(grid=grid, target=target_cell, device=device, planners=planners, entries=entries,
                     stages=self._stages)
        self._pool = None
        self._parts = None
        self._workers: list = []
        if workers > 1 and len(self._chunks) > 1:
            # Forked now, with _WORK set; the chunks are dispatched at once and collected by result().
            try:
                before = set(multiprocessing.active_children())
                self._pool = multiprocessing.get_context("fork").Pool(workers)
                self._workers = [p for p in multiprocessing.active_children() if p not in before]
                self._parts = self._pool.imap_unordered(_plan_entries, self._chunks)
            except BaseException:
                _WORK.clear()
                raise

    def result(self, progress=None) -> AccessMap:
        """The map, once every entry is planned (here, when there is one worker)."""
        rows = []
        try:
            parts = self._parts_alive() if self._pool is not None else map(_plan_entries, self._chunks)
            for part in parts:
                rows.extend(part)
                if progress is not None:
                    progress(len(rows), len(self.entries))
        finally:
            self.cancel()
        rows.sort()
        return AccessMap(entry_cells=self.entries, reachable=np.array([r[1] for r in rows], bool),
                         min_clearance_mm=np.array([r[2] for r in rows], float),
                         length_mm=np.array([r[3] for r in rows], float), planner=[r[4] for r in rows],
                         mean_clearance_mm=np.array([r[5] for r in rows], float),
                         target_cell=self.target_cell, time_s=self._clock.elapsed_s, workers=self.workers,
                         stats={"stages": self._stages}, entry_ras=self._entry_ras)

    def _parts_alive(self):
        """The workers' chunks as they finish; a worker that dies takes its chunk with it, and a
        process pool would wait for it forever, so the wait checks the workers every second."""
        while True:
            try:
                yield self._parts.next(timeout=1.0)
            except StopIteration:
                return
            except multiprocessing.TimeoutError:
                dead = [p.exitcode for p in self._workers if p.exitcode not in (None, 0)]
                if dead:
                    raise RuntimeError(f"an access-map worker process died (exit code {dead[0]}); the map is "
                                       "incomplete") from None

    def cancel(self) -> None:
        """Stop the workers (nothing happens once the map is collected)."""
        if self._pool is not None:
            self._pool.terminate()
            self._pool.join()
            self._pool = None
        _WORK.clear()


def start_access_map(grid: OccupancyGrid, target_cell, device: Device | None = None, fallback: str | None = None,
                     workers: int | None = None) -> PendingAccessMap:
    """Start :func:`access_map` in worker processes and return at once (its errors are raised here).

    One map at a time: the workers inherit what they plan with from this process when they fork.
    """
    if fallback is not None and fallback not in FALLBACKS:
        raise PlannerInputError(f"the access map's fallback must be one of {', '.join(FALLBACKS)}, got {fallback!r}")
    if _WORK:
        raise RuntimeError("another access map is being computed in this process")
    if workers is None:
        from ..threads import choose_threads
        workers = max(1, choose_threads()[0])
    workers = max(1, min(int(workers), os.cpu_count() or 1))
    return PendingAccessMap(grid, tuple(int(v) for v in target_cell), device, fallback, workers)



def surface_scores(grid: OccupancyGrid, access: AccessMap):
    """The brain surface (vtkPolyData, RAS) with each vertex's nearest entry candidate's scores as
    point scalars: ``min_clearance_mm`` (0 unreachable, -1 no entry candidate within 2 voxels),
    ``reachable`` and ``length_mm``."""
    from scipy.spatial import cKDTree
    from vtk.util import numpy_support

    from ..anatomy.grid_io import brain_surface_ras

    surface = brain_surface_ras(grid)
    vertices = numpy_support.vtk_to_numpy(surface.GetPoints().GetData()).astype(float)
    entries_ras = grid.index_to_ras_points(access.entry_cells.astype(float))
    distance, nearest = cKDTree(entries_ras).query(vertices)
    near = distance <= 2.0 * float(grid.spacing_mm.max())
    clearance = np.where(access.reachable[nearest], access.min_clearance_mm[nearest], 0.0)
    columns = {"min_clearance_mm": np.where(near, clearance, -1.0),
               "reachable": np.where(near, access.reachable[nearest], False).astype(np.float32),
               "length_mm": np.where(near & access.reachable[nearest], access.length_mm[nearest], 0.0)}
    for name, values in columns.items():
        array = numpy_support.numpy_to_vtk(np.ascontiguousarray(values, np.float32), deep=True)
        array.SetName(name)
        surface.GetPointData().AddArray(array)
    surface.GetPointData().SetActiveScalars("min_clearance_mm")
    return surface


def write_surface_vtk(surface, path) -> None:
    """A legacy .vtk model in LPS (Slicer's convention for model files), with its point scalars."""
    import vtk

    from ..io_utils import atomic_path

    flip = vtk.vtkTransform()
    flip.Scale(-1.0, -1.0, 1.0)
    transformed = vtk.vtkTransformPolyDataFilter()
    transformed.SetInputData(surface)
    transformed.SetTransform(flip)
    transformed.Update()
    with atomic_path(path) as tmp:
        writer = vtk.vtkPolyDataWriter()
        writer.SetFileName(str(tmp))
        writer.SetHeader("CatheterRLPlanner accessibility map SPACE=LPS")
        writer.SetFileTypeToBinary()
        writer.SetInputData(transformed.GetOutput())
        if not writer.Write():
            raise OSError(f"could not write {path}")


def write_access_outputs(grid: OccupancyGrid, access: AccessMap, folder, summary: dict):
    """The map's files in ``folder``: ``access.nrrd`` (clearance), ``access_length_mm.nrrd``,
    ``access.vtk`` (the scored brain surface) and ``access.json`` (``summary``). Returns the surface."""
    from pathlib import Path

    from ..anatomy.grid_io import write_volume_nrrd
    from ..io_utils import write_json_atomic

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    write_volume_nrrd(grid, access.volume(grid.shape, access.min_clearance_mm), folder / "access.nrrd")
    write_volume_nrrd(grid, access.volume(grid.shape, access.length_mm), folder / "access_length_mm.nrrd")
    surface = surface_scores(grid, access)
    write_surface_vtk(surface, folder / "access.vtk")
    write_json_atomic(folder / "access.json", summary)
    return surface
