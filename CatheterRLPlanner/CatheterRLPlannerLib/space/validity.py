"""The one validity checker: where the catheter may be, and which motions it may make.

Every planner and both RL environments decide validity with the rules of this module (as OMPL's
planners share one ``StateValidityChecker`` and motion validator):

* **a cell** is valid when it is inside the grid and free (the occupancy grid is the configuration
  space: a free cell keeps the catheter radius from every obstacle);
* **a grid move** is valid under the box rule: every cell of the move's box is free, so a diagonal
  move never squeezes between obstacle cells that touch at a corner (:func:`box_move_free`, and
  :func:`.gridgraph.move_box_offsets` for fixed strides);
* **a point** (continuous grid index) is valid when it is inside the grid, its nearest cell is free
  and the clearance map interpolated linearly there is at least the catheter radius
  (:func:`point_free` in the kernels, :func:`clearance_along` and :func:`polylines_keep_clearance`
  from Python). **Arcs and polylines** are valid when their points are, sampled densely: the
  steering environment samples each arc at quarter steps, returned paths are sampled every tenth
  of a voxel;
* **a straight segment** for the sampling planner is valid when every point of it has a free
  interpolation stencil, checked exactly by a voxel walk without a sampling step
  (:func:`segment_free`, :func:`motion_valid`). That is stricter than the point rule (a point whose
  stencil is free has an interpolated clearance of at least the radius), so RRT*'s segments also
  pass the point rule.

:class:`ValidityChecker` wraps these rules for one grid; the compiled kernels take flat padded
arrays (:mod:`.gridgraph`) so that the environments can run them on their own packed maps.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from scipy import ndimage

from ..anatomy.grid import OccupancyGrid
from .gridgraph import move_box_offsets, padded_free_grid, stencil_free_grid, to_padded_flat
from .polyline import resample_polyline


# --------------------------------------------------------------------------------------------
# Cells and straight segments on a grid padded by one occupied cell (planners)
# --------------------------------------------------------------------------------------------
@numba.njit(cache=True)
def cell_free(free, strides, cell):
    index = 0
    for axis in range(cell.shape[0]):
        index += (cell[axis] + 1) * strides[axis]
    return free[index] != 0


@numba.njit(cache=True)
def segment_free(free, strides, a, b):
    """Every voxel touched by the segment a->b (continuous grid indices) is free.

    ``free`` is the flat free mask of the grid padded by one occupied cell on every side, with
    ``strides`` of that padded array. Voxel v holds the points p with v - 0.5 <= p < v + 0.5.
    """
    ndim = a.shape[0]
    current = np.empty(ndim, np.int64)
    end = np.empty(ndim, np.int64)
    step = np.zeros(ndim, np.int64)
    t_max = np.full(ndim, np.inf)
    t_delta = np.full(ndim, np.inf)
    for axis in range(ndim):
        current[axis] = int(np.floor(a[axis] + 0.5))
        end[axis] = int(np.floor(b[axis] + 0.5))
        delta = b[axis] - a[axis]
        if delta > 0:
            step[axis] = 1
            t_delta[axis] = 1.0 / delta
            t_max[axis] = (current[axis] + 0.5 - a[axis]) / delta
        elif delta < 0:
            step[axis] = -1
            t_delta[axis] = -1.0 / delta
            t_max[axis] = (current[axis] - 0.5 - a[axis]) / delta
    if not cell_free(free, strides, current):
        return False
    probe = np.empty(ndim, np.int64)
    tied = np.empty(ndim, np.int64)
    for _ in range(1 << 20):
        same = True
        for axis in range(ndim):
            if current[axis] != end[axis]:
                same = False
        if same:
            return True
        t_next = np.inf
        for axis in range(ndim):
            if t_max[axis] < t_next:
                t_next = t_max[axis]
        if t_next > 1.0:
            return True
        count = 0
        for axis in range(ndim):
            if t_max[axis] - t_next <= 1e-9:
                tied[count] = axis
                count += 1
        if count > 1:
            # The segment crosses an edge or a corner: the voxels beside it touch it too.
            for subset in range(1, (1 << count) - 1):
                for axis in range(ndim):
                    probe[axis] = current[axis]
                for bit in range(count):
                    if subset & (1 << bit):
                        probe[tied[bit]] += step[tied[bit]]
                if not cell_free(free, strides, probe):
                    return False
        for bit in range(count):
            axis = tied[bit]
            current[axis] += step[axis]
            t_max[axis] += t_delta[axis]
        if not cell_free(free, strides, current):
            return False
    return True


@numba.njit(cache=True)
def motion_valid(stencil_free, strides, a, b, shifted_a, shifted_b):
    """Every point of the open segment a->b (grid indices) has a free interpolation stencil.

    ``stencil_free`` comes from :func:`stencil_free_grid`. The point p lies in stencil cell
    floor(p), that is in shifted voxel round(p - 0.5). The ends move inwards by a hair so that a
    segment leaving a cell centre is judged by the stencils it actually enters.
    """
    for axis in range(a.shape[0]):
        hair = 1e-7 * (b[axis] - a[axis])
        shifted_a[axis] = a[axis] - 0.5 + hair
        shifted_b[axis] = b[axis] - 0.5 - hair
    return segment_free(stencil_free, strides, shifted_a, shifted_b)


# --------------------------------------------------------------------------------------------
# Grid moves on the environments' 3D padded layout
# --------------------------------------------------------------------------------------------
@numba.njit(cache=True, inline="always")
def box_move_free(position, moves, a, stride_i, stride_j, occupancy):
    """The box rule (:func:`.gridgraph.move_box_offsets`) on a 3D padded layout: every cell of move
    ``a``'s box from flat index ``position`` is free in ``occupancy`` (1 = occupied)."""
    di, dj, dk = moves[a, 0], moves[a, 1], moves[a, 2]
    for si in (0, 1):
        for sj in (0, 1):
            for sk in (0, 1):
                if si + sj + sk == 0:
                    continue
                if (si and di == 0) or (sj and dj == 0) or (sk and dk == 0):
                    continue
                if occupancy[position + si * di * stride_i + sj * dj * stride_j + sk * dk] != 0:
                    return False
    return True


# --------------------------------------------------------------------------------------------
# Points, arcs and polylines against the interpolated clearance map
# --------------------------------------------------------------------------------------------
# --------------------------------------------------------------------------------------------
# The look-ahead evaluates a few hundred arc points per rollout and step. These kernels take and
# return scalars (a point is x0, x1, x2): array views made in that loop cost a reference count
# each, and the two threads stepping rollouts in parallel would contend for the shared arrays'.
@numba.njit(cache=True)
def outside_index(ps0, ps1, ps2, pad, ndim, x0, x1, x2):
    """Whether a continuous index position is outside the (unpadded) grid."""
    if x0 < 0.0 or x0 > ps0 - 2 * pad - 1 or x1 < 0.0 or x1 > ps1 - 2 * pad - 1:
        return True
    return ndim == 3 and (x2 < 0.0 or x2 > ps2 - 2 * pad - 1)


@numba.njit(cache=True)
def clearance_at_index(clearance, offset, ps0, ps1, ps2, pad, ndim, x0, x1, x2, clip_mm):
    """Clearance (mm) at a continuous index position, linear interpolation; -1 outside the grid (so
    that even a zero catheter radius never leaves it)."""
    if outside_index(ps0, ps1, ps2, pad, ndim, x0, x1, x2):
        return -1.0
    return interpolated_clearance(clearance, offset, ps0, ps1, ps2, pad, ndim, x0, x1, x2, clip_mm)


@numba.njit(cache=True)
def interpolated_clearance(clearance, offset, ps0, ps1, ps2, pad, ndim, x0, x1, x2, clip_mm):
    """:func:`_clearance_at` of a position known to be inside the grid."""
    x0 += pad
    base_i = min(int(math.floor(x0)), ps0 - 2)
    weight_i = x0 - base_i
    x1 += pad
    base_j = min(int(math.floor(x1)), ps1 - 2)
    weight_j = x1 - base_j
    base_k, weight_k = 0, 0.0
    if ndim == 3:
        x2 += pad
        base_k = min(int(math.floor(x2)), ps2 - 2)
        weight_k = x2 - base_k
    stride_i = ps1 * ps2
    value = 0.0
    for di in (0, 1):
        wi = weight_i if di else 1.0 - weight_i
        for dj in (0, 1):
            wj = weight_j if dj else 1.0 - weight_j
            for dk in (0, 1):
                if ndim == 2 and dk == 1:
                    continue
                wk = (weight_k if dk else 1.0 - weight_k) if ndim == 3 else 1.0
                w = wi * wj * wk
                if w == 0.0:
                    continue
                value += w * clearance[offset + (base_i + di) * stride_i + (base_j + dj) * ps2 + base_k + dk]
    return value * clip_mm


@numba.njit(cache=True)
def point_free(occupancy, clearance, offset, ps0, ps1, ps2, pad, ndim, x0, x1, x2, clip_mm, radius_mm, sure_free):
    """Clearance >= the catheter radius and the nearest cell free (which a zero radius needs).

    ``sure_free`` (the map's ``MapSet.clearance_sure_free``): a stored clearance at the nearest cell
    at least this large proves the interpolated one >= the radius, since the nearest cell is one of
    the interpolation's corners and no two neighbouring cells differ by more than the map's largest
    step. The answer is the same; the interpolation is skipped wherever the tip is far from obstacles.
    """
    if outside_index(ps0, ps1, ps2, pad, ndim, x0, x1, x2):
        return False
    flat = offset + ((int(math.floor(x0 + 0.5)) + pad) * ps1 + int(math.floor(x1 + 0.5)) + pad) * ps2
    if ndim == 3:
        flat += int(math.floor(x2 + 0.5)) + pad
    if clearance[flat] >= sure_free:
        return occupancy[flat] == 0
    if interpolated_clearance(clearance, offset, ps0, ps1, ps2, pad, ndim, x0, x1, x2, clip_mm) < radius_mm:
        return False
    return occupancy[flat] == 0


def clearance_along(grid: OccupancyGrid, points_ras: np.ndarray, nogo: bool = False) -> np.ndarray:
    """Clearance (mm) at RAS points, linearly interpolated; 0 outside the grid, inf on a map
    without obstacles. ``nogo=True``: the clearance to the no-go structures alone (beyond their
    margins, the brain boundary left out)."""
    index = grid.ras_to_index_points(points_ras)
    field = grid.nogo_clearance() if nogo else grid.clearance_mm
    values = ndimage.map_coordinates(field, index.T, order=1, mode="nearest")
    # An infinite clearance (no obstacle at all) times a zero interpolation weight is NaN.
    values[np.isnan(values)] = np.inf
    outside = ~grid.contains_index(index)
    values[outside] = 0.0
    return values


def polyline_keeps_clearance(grid, points_ijk: np.ndarray) -> bool:
    """:func:`polylines_keep_clearance` of one polyline."""
    return bool(polylines_keep_clearance(grid, [points_ijk])[0])


def polylines_keep_clearance(grid, polylines_ijk: list[np.ndarray]) -> np.ndarray:
    """(N,) bool: whether each polyline through grid-index points stays in the grid, in free cells
    and at least the catheter radius from every obstacle, sampled every tenth of a voxel."""
    if not polylines_ijk:
        return np.zeros(0, bool)
    step_mm = 0.1 * float(np.min(grid.spacing_mm))
    samples = [resample_polyline(grid.index_to_ras_points(np.asarray(points, float)), step_mm)
               for points in polylines_ijk]
    starts = np.cumsum([0] + [len(s) for s in samples[:-1]])
    return ~np.logical_or.reduceat(~points_valid_ras(grid, np.vstack(samples)), starts)


def points_valid_ras(grid: OccupancyGrid, points_ras: np.ndarray) -> np.ndarray:
    """(N,) bool, the point rule at RAS points: inside the grid, the nearest cell free, and the
    interpolated clearance at least the catheter radius."""
    cells = np.rint(grid.ras_to_index_points(points_ras)).astype(int)
    inside = grid.contains_index(cells)
    valid = inside.copy()
    valid[inside] = ~grid.occupancy[tuple(cells[inside].T)]
    valid &= clearance_along(grid, points_ras) >= grid.catheter_radius_mm
    return valid


class ValidityChecker:
    """The validity rules of this module for one grid (see the module docstring).

    Built once per grid (a planner's ``prepare``); the padded masks are shared by every query.
    Cells are grid indices (ndim ints), points continuous grid indices (ndim floats).
    """

    def __init__(self, grid: OccupancyGrid):
        self.grid = grid
        self.free_flat, self.strides, self.padded_shape = padded_free_grid(grid)
        self._stencil_flat: np.ndarray | None = None

    @property
    def stencil_flat(self) -> np.ndarray:
        """The flat mask of padded cells whose interpolation stencil is all free (segment checks)."""
        if self._stencil_flat is None:
            self._stencil_flat = stencil_free_grid(self.free_flat.reshape(self.padded_shape)).ravel()
        return self._stencil_flat

    def cell_valid(self, cell) -> bool:
        """Inside the grid and free."""
        cell = np.asarray(cell, np.int64)
        if cell.shape != (self.grid.ndim,) or np.any(cell < 0) or np.any(cell >= self.grid.shape):
            return False
        return bool(self.free_flat[int(to_padded_flat(cell, self.strides, 1))])

    def move_valid(self, cell, move) -> bool:
        """A unit move from a valid cell under the box rule."""
        move = np.asarray(move, np.int64)
        if not self.cell_valid(cell) or move.shape != (self.grid.ndim,) or np.abs(move).max() != 1:
            return False
        box = move_box_offsets(move[None, :], self.strides)[0]
        origin = int(to_padded_flat(np.asarray(cell), self.strides, 1))
        return bool(all(self.free_flat[origin + offset] for offset in box))

    def segment_valid(self, a_ijk, b_ijk) -> bool:
        """Every point of the segment has a free interpolation stencil (the sampling planner's rule)."""
        a = np.asarray(a_ijk, np.float64)
        b = np.asarray(b_ijk, np.float64)
        return bool(motion_valid(self.stencil_flat, self.strides, a, b, np.empty_like(a), np.empty_like(a)))

    def points_valid(self, points_ijk: np.ndarray) -> np.ndarray:
        """(N,) bool, the point rule at each continuous grid index."""
        points_ijk = np.asarray(points_ijk, float).reshape(-1, self.grid.ndim)
        return points_valid_ras(self.grid, self.grid.index_to_ras_points(points_ijk))

    def polylines_valid(self, polylines_ijk: list[np.ndarray]) -> np.ndarray:
        """(N,) bool, the point rule along each polyline every tenth of a voxel."""
        return polylines_keep_clearance(self.grid, polylines_ijk)
