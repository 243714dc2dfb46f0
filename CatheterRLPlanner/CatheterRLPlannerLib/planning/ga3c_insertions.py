"""GA3C's re-aimed insertions: where no rollout found a path, search the insertion headings again.

Clear insertions can be a thin set that random headings seldom hit, while the clearance shortfall
of each heading's own arc to the goal falls smoothly towards them: :func:`reaim_insertions` draws
batches of headings around the least blocked ones so far, until one arc is clear.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..space.curves import CurveChecker, unit
from .ga3c_connections import chain_shortfalls, goal_arcs


# Where a plan's rollouts find no path (not even through _connect_trails), its insertions are searched
# again (reaim_insertions): batches of K headings, each drawn near the best 1 in REAIM_CHILDREN of
# each kind (forward, reversed) kept so far, ranked by how far their own arc to the goal falls short
# of the clearance (CurveChecker.shortfall_each), turned by a normal angle of REAIM_FIRST_SPREAD times
# the wider of the training and the device's single-arc cones, shrinking by REAIM_SHRINK a batch;
# at most REAIM_MAX_BATCHES batches, and none after REAIM_PATIENCE batches that did not bring the best
# shortfall below REAIM_PROGRESS times itself. A clear arc ends the search with that path. Clear
# insertions can be a thin set that random headings seldom hit, while the shortfall falls smoothly
# towards them; a batch costs arc checks, not a rollout. A failed search ends the plan: rolling the
# policy out again from the least blocked insertions found no path (docs/benchmarks.md).
REAIM_MAX_BATCHES = 12
REAIM_CHILDREN = 8
REAIM_FIRST_SPREAD = 0.25
REAIM_SHRINK = 0.7
REAIM_PATIENCE = 3
REAIM_PROGRESS = 0.9
REAIM_STREAM = 1_000_003


@dataclass
class InsertionSearch:
    """What :func:`reaim_insertions` found: the clear arcs of its last batch (rollout -> pieces,
    empty when none was), how many batches it drew, and the best shortfall of each (mm^2)."""

    found: dict[int, np.ndarray]
    batches: int
    best_mm2: list[float]


def first_spread(cone_deg: float, kappa: float, chord_mm: float) -> float:
    """The first batch's spread (rad): REAIM_FIRST_SPREAD times the wider of the training cone and
    the device's single-arc cone on the chord, asin(kappa D / 2)."""
    return REAIM_FIRST_SPREAD * max(np.radians(cone_deg), float(np.arcsin(min(1.0, kappa * chord_mm / 2.0))))


def reaim_insertions(checker: CurveChecker, insertions: np.ndarray, shortfall: np.ndarray, kinds,
                      starts_mm: np.ndarray, goals_mm: np.ndarray, kappa: float, spread_rad: float,
                      rng: np.random.Generator, planar: bool, connect=None) -> InsertionSearch:
    """Search the insertion headings of a batch that found no path (see ``REAIM_MAX_BATCHES``).

    ``kinds`` are index arrays of rollouts sharing a start and a goal (forward, reversed). Within
    each, the kept headings are the best of all drawn so far, as many as the kind has rollouts; the
    best 1 in ``REAIM_CHILDREN`` of them are the parents of the next batch, each new heading a
    parent's turned by a normal angle of the current spread (in the map's plane in 2D). The first
    batch with a clear arc ends the search.

    ``connect(headings)`` gives each start's connection to its goal at those insertion headings as
    (within κ_max, valid, pieces (N, W, PIECE_WIDTH), counts); by default the one arc (:func:`goal_arcs`).
    """
    if connect is None:
        def connect(headings):
            within, valid, closing = goal_arcs(checker, starts_mm, headings, goals_mm, kappa)
            return within, valid, closing[:, None, :], np.ones(len(closing), np.int64)

    kept, kept_shortfall = insertions.copy(), shortfall.copy()
    best_so_far, stale, history = float(shortfall.min()), 0, []
    batch_index = 0
    for batch_index in range(1, REAIM_MAX_BATCHES + 1):
        headings = kept.copy()
        for slots in kinds:
            candidates = slots[np.isfinite(kept_shortfall[slots])]
            if not len(candidates):
                continue            # no arc of this kind within κ_max: nothing to aim by
            count = max(1, len(slots) // REAIM_CHILDREN)
            parents = candidates[np.argsort(kept_shortfall[candidates], kind="stable")[:count]]
            base = kept[np.resize(parents, len(slots))]
            turn = rng.normal(size=base.shape) * spread_rad
            if planar:
                turn[:, 2] = 0.0
            turn -= np.sum(turn * base, axis=1, keepdims=True) * base
            headings[slots] = unit(base + turn)
        spread_rad *= REAIM_SHRINK
        within, valid, pieces, counts = connect(headings)
        drawn = chain_shortfalls(checker, within, valid, pieces, counts)
        history.append(float(drawn.min()))
        if valid.any():
            paths = {int(rollout): pieces[rollout, :counts[rollout]] for rollout in np.flatnonzero(valid)}
            return InsertionSearch(paths, batch_index, history)
        for slots in kinds:
            pool_h = np.concatenate([kept[slots], headings[slots]])
            pool_s = np.concatenate([kept_shortfall[slots], drawn[slots]])
            best = np.argsort(pool_s, kind="stable")[:len(slots)]
            kept[slots], kept_shortfall[slots] = pool_h[best], pool_s[best]
        if history[-1] < REAIM_PROGRESS * best_so_far:
            best_so_far, stale = history[-1], 0
        else:
            stale += 1
            if stale >= REAIM_PATIENCE:
                break
    return InsertionSearch({}, batch_index, history)
