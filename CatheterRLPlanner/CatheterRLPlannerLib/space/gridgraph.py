"""The grid as a graph: unit moves, padded flat layouts, the box rule and connectivity.

Every planner and both RL environments index the occupancy grid the same way: the free mask is
padded with occupied cells, flattened in C order, and a cell is addressed by one flat index. The
padding lets compiled kernels step to a neighbour without a bounds check. This module is the one
place that converts between grid cells and those flat indices (:func:`to_padded_flat`,
:func:`from_padded_flat`) and that defines which unit moves exist and which are admissible.
"""

from __future__ import annotations

from itertools import product

import numba
import numpy as np

from ..anatomy.grid import OccupancyGrid


def neighbour_offsets(ndim: int) -> np.ndarray:
    """(8 or 26, ndim) int64: the unit moves of a 2D or 3D grid, in the fixed order that every
    planner and the grid-move RL environment share (the environment's action order)."""
    return np.array([d for d in product((-1, 0, 1), repeat=ndim) if any(d)], dtype=np.int64)


def padded_strides(padded_shape) -> np.ndarray:
    """(ndim,) int64 C-order strides of an array of ``padded_shape``."""
    padded_shape = [int(n) for n in padded_shape]
    return np.array([int(np.prod(padded_shape[axis + 1:])) for axis in range(len(padded_shape))], dtype=np.int64)


def to_padded_flat(cells, strides: np.ndarray, pad, offset: int = 0) -> np.ndarray:
    """Flat indices of grid ``cells`` (..., ndim) in an array padded by ``pad`` cells per axis
    (a scalar, or one value per axis) with C-order ``strides``, starting at ``offset``."""
    cells = np.asarray(cells, dtype=np.int64)
    return (cells + np.asarray(pad, dtype=np.int64)) @ np.asarray(strides, dtype=np.int64) + int(offset)


def from_padded_flat(flat, padded_shape, pad, offset: int = 0) -> np.ndarray:
    """The inverse of :func:`to_padded_flat`: (..., ndim) grid cells of flat padded indices."""
    local = np.asarray(flat, dtype=np.int64) - offset
    padded = np.stack(np.unravel_index(local, tuple(int(n) for n in padded_shape)), axis=-1)
    return padded - np.asarray(pad, dtype=np.int64)


def padded_free_grid(grid: OccupancyGrid) -> tuple[np.ndarray, np.ndarray, tuple[int, ...]]:
    """The free mask padded by one occupied cell on every side: (flat uint8 mask, strides, padded shape).

    Cell ``c`` of the grid is flat index ``to_padded_flat(c, strides, 1)``.
    """
    padded = np.pad(grid.free, 1, constant_values=False).astype(np.uint8)
    return padded.ravel(), padded_strides(padded.shape), padded.shape


def move_box_offsets(moves: np.ndarray, strides: np.ndarray) -> np.ndarray:
    """(moves, 2**ndim - 1) flat offsets of the cells a unit move sweeps: every cell of its box.

    The box rule: a diagonal move is admissible only when the cells beside it are free too;
    otherwise the catheter would squeeze through the corner where two obstacle cells touch. Rows
    are padded by repeating the move itself, so a kernel can check every column.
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


def stencil_free_grid(padded_free: np.ndarray) -> np.ndarray:
    """From a padded free mask (any shape), the mask of cells whose 2^d interpolation stencil is all free.

    Padded index q stands for the stencil of cells q .. q + 1 on every axis; the box AND is
    separable, one pair of neighbours per axis.
    """
    stencil = padded_free.astype(bool)
    for axis in range(stencil.ndim):
        lead = [slice(None)] * stencil.ndim
        follow = [slice(None)] * stencil.ndim
        last = [slice(None)] * stencil.ndim
        lead[axis], follow[axis], last[axis] = slice(0, -1), slice(1, None), slice(-1, None)
        stencil[tuple(lead)] &= stencil[tuple(follow)]
        stencil[tuple(last)] = False
    return stencil.astype(np.uint8)


def largest_neighbour_step(values: np.ndarray) -> float:
    """The largest absolute difference between two cells of a 3D array that touch (26-neighbours)."""
    return float(_largest_neighbour_step(np.ascontiguousarray(values)))


@numba.njit(cache=True, parallel=True)
def _largest_neighbour_step(values):
    n0, n1, n2 = values.shape
    per_slice = np.zeros(n0)
    for i in numba.prange(n0):
        largest = 0.0
        for j in range(n1):
            for k in range(n2):
                v = values[i, j, k]
                # Each touching pair once: the 13 neighbours "after" this cell.
                for di in range(0, 2):
                    for dj in range(-1, 2):
                        for dk in range(-1, 2):
                            if di == 0 and (dj < 0 or (dj == 0 and dk <= 0)):
                                continue
                            a, b, c = i + di, j + dj, k + dk
                            if a >= n0 or b < 0 or b >= n1 or c < 0 or c >= n2:
                                continue
                            step = abs(values[a, b, c] - v)
                            if step > largest:
                                largest = step
        per_slice[i] = largest
    return per_slice.max() if n0 > 0 else 0.0
