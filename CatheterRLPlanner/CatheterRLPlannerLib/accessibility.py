"""The accessibility map as an application: every entry candidate of a grid planned to one target in
worker processes (one per core the thread policy grants, each with the grid prepared once), the
scored brain surface, and the map's files. The search itself is :class:`.planning.access.AccessSearch`.
"""

from __future__ import annotations

import multiprocessing
import os

import numpy as np

from .anatomy.grid import OccupancyGrid
from .device import Device
from .planning.access import AccessMap, AccessSearch
from .planning.contract import Stopwatch

_CHUNK = 128
# What a forked worker plans with: set in the parent before the pool starts, inherited by fork.
_WORK: dict = {}


def _plan_entries(indices: np.ndarray) -> list:
    return _WORK["search"].plan(indices)


def access_map(grid: OccupancyGrid, target_cell, device: Device | None = None, fallback: str | None = None,
               workers: int | None = None, progress=None) -> AccessMap:
    """Score every entry candidate of ``grid`` for ``target_cell`` (:mod:`.planning.access`).

    ``progress(done, total)`` is called as chunks finish. Raises ``InvalidProblemError`` for a
    target outside the grid or occupied, and :class:`PlannerInputError` for an empty entry region
    or an unknown fallback.
    """
    return start_access_map(grid, target_cell, device, fallback, workers).result(progress)


class PendingAccessMap:
    """An access map whose entries are being planned in worker processes (:func:`start_access_map`):
    the caller can do other work meanwhile, then :meth:`result` waits for the map."""

    def __init__(self, search: AccessSearch, workers: int) -> None:
        self.search, self.workers = search, workers
        self._clock = Stopwatch()
        self._chunks = [np.arange(start, min(start + _CHUNK, len(search.entries)))
                        for start in range(0, len(search.entries), _CHUNK)]
        _WORK.update(search=search)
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
                    progress(len(rows), len(self.search.entries))
        finally:
            self.cancel()
        return self.search.collect(rows, self._clock.elapsed_s, self.workers)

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
    if _WORK:
        raise RuntimeError("another access map is being computed in this process")
    if workers is None:
        from .threads import choose_threads
        workers = max(1, choose_threads()[0])
    workers = max(1, min(int(workers), os.cpu_count() or 1))
    return PendingAccessMap(AccessSearch(grid, target_cell, device, fallback), workers)


def surface_scores(grid: OccupancyGrid, access: AccessMap):
    """The brain surface (vtkPolyData, RAS) with each vertex's nearest entry candidate's scores as
    point scalars: ``min_clearance_mm`` (0 unreachable, -1 no entry candidate within 2 voxels),
    ``reachable`` and ``length_mm``."""
    from scipy.spatial import cKDTree
    from vtk.util import numpy_support

    from .anatomy.grid_io import brain_surface_ras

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

    from .io_utils import atomic_path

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

    from .anatomy.grid_io import write_volume_nrrd
    from .io_utils import write_json_atomic

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    write_volume_nrrd(grid, access.volume(grid.shape, access.min_clearance_mm), folder / "access.nrrd")
    write_volume_nrrd(grid, access.volume(grid.shape, access.length_mm), folder / "access_length_mm.nrrd")
    surface = surface_scores(grid, access)
    write_surface_vtk(surface, folder / "access.vtk")
    write_json_atomic(folder / "access.json", summary)
    return surface
