"""GA3C's ranking: which of a plan's successful rollouts becomes the plan.

* :func:`best_curve` (steering): every path checked whole on the user's grid and against the
  device's length and entry angle; then, with the safest objective, the most clearance from the
  no-go structures within its length budget, or else the most clearance among the paths within
  ``LENGTH_SLACK`` of the shortest;
* :func:`rank_paths` (cell moves): the smoothest measured trajectory, then the shortest, among
  those that keep the catheter's clearance.
"""

from __future__ import annotations

import numpy as np

from ..space.curves import PIECE_WIDTH, CurveChecker, reverse_pieces
from ..trajectory import DEFAULT_CONVERSION, evaluate_paths
from .arcs import SAFEST_CLEARANCE_RESOLUTION_MM
from .contract import SAFEST_LENGTH_RATIO, PlanningProblem

# A steering plan is the path keeping the most clearance among those at most this much longer
# than the shortest one its rollouts found.
LENGTH_SLACK = 0.03


def best_curve(checker: CurveChecker, problem: PlanningProblem, found: dict,
                is_reversed: np.ndarray) -> tuple[int | None, np.ndarray | None]:
    """The rollout whose path is best, and its pieces from the entry to the target.

    Every path is checked whole on the user's grid and against the device's length and entry
    angle. Among those within ``LENGTH_SLACK`` of the shortest, the one keeping the most
    clearance wins: a few per cent longer buys distance from the vessels.
    """
    device = problem.resolved_device
    rollouts = sorted(found)
    if not rollouts:
        return None, None
    chains = [reverse_pieces(found[r]) if is_reversed[r] else found[r] for r in rollouts]
    width = max(len(chain) for chain in chains)
    packed = np.zeros((len(chains), width, PIECE_WIDTH))
    for index, chain in enumerate(chains):
        packed[index, :len(chain)] = chain
    valid = checker.valid_each(packed, np.asarray([len(chain) for chain in chains], np.int64))
    lengths = np.asarray([chain[:, 10].sum() for chain in chains])
    if device.max_length_mm is not None:
        valid &= lengths <= device.max_length_mm
    if device.max_entry_angle_deg is not None:
        normal = checker.inward_normal_mm(problem.start_cell)
        if normal is not None:
            entry_cos = np.asarray([chain[0, 3:6] @ normal for chain in chains])
            valid &= entry_cos >= np.cos(np.radians(device.max_entry_angle_deg)) - 1e-12
    if not valid.any():
        return None, None
    shortest = lengths[valid].min()
    if problem.safest:
        # The safest objective: the most clearance from the no-go structures within its length budget.
        close = np.flatnonzero(valid & (lengths <= shortest * SAFEST_LENGTH_RATIO * (1 + 1e-12)))
        counts = np.asarray([len(chains[index]) for index in close], np.int64)
        nogo = checker.nogo_min_mean_each(packed[close], counts)
        key = np.floor(np.minimum(nogo[:, 0], 1e6) / SAFEST_CLEARANCE_RESOLUTION_MM)
        best = int(close[np.lexsort((-np.minimum(nogo[:, 1], 1e6), -key))[0]])
        return rollouts[best], chains[best]
    close = np.flatnonzero(valid & (lengths <= shortest * (1.0 + LENGTH_SLACK)))
    clearances = [checker.min_clearance_mm(chains[index]) for index in close]
    best = int(close[int(np.argmax(clearances))])
    return rollouts[best], chains[best]


def rank_paths(grid, paths: list[np.ndarray], kappa_max_per_mm: float, conversion: str | None = None,
               measured: dict | None = None) -> int | None:
    """The best path's index: smoothest (curvature over the device's ``kappa_max_per_mm``), then
    shortest, among those whose measured trajectory keeps the catheter's clearance (None when none
    does: a success must be a safe one). ``measured`` keeps each path's measurement (None when
    unsafe) for a later ranking."""
    kappa = float(kappa_max_per_mm)
    conversion = conversion or DEFAULT_CONVERSION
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


def _signature(path: np.ndarray) -> bytes:
    return np.ascontiguousarray(path, float).tobytes()
