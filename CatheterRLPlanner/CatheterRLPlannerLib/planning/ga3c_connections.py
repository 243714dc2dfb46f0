"""GA3C's goal connections: the closing arc from a rollout's tip, and two-piece connections from its trail.

After every step each steering rollout tries :func:`goal_arcs`, the one arc from its tip at its
heading to its goal; :func:`arc_shortfalls` says how far a blocked arc falls short of the
clearance, which :mod:`.ga3c_insertions` aims by. Where no rollout connected,
:func:`connect_trails` tries ``arcs``' closed-form family from states along the trails.
"""

from __future__ import annotations

import numpy as np

from ..space.curves import CurveChecker, arc_to_point, pack_pieces
from .arcs import ArcsPlanner, CurveCandidates, connection_candidates

# Where no rollout's tip reached its goal with one arc, two-piece connections are tried from at
# most this many of the rollouts' states (evenly spaced along each trail), and the shortest valid
# path's whole chain is checked up to this many times.
MAX_CONNECTION_STATES = 512
MAX_CONNECTION_TRIES = 8


def goal_arcs(checker: CurveChecker, tips_mm: np.ndarray, headings: np.ndarray, goals_mm: np.ndarray,
               kappa: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The one arc from each tip at its heading to its goal: (within κ_max, valid on the grid, the
    arcs as pieces (N, PIECE_WIDTH))."""
    arcs = arc_to_point(tips_mm, headings, goals_mm)
    within = arcs["ok"] & (arcs["kappa"] <= kappa * (1.0 + 1e-9))
    closing = pack_pieces(tips_mm, headings, arcs["bend"], arcs["kappa"], arcs["length"])
    valid = np.zeros(len(tips_mm), bool)
    valid[within] = checker.valid_each(closing[within][:, None, :], np.ones(int(within.sum()), np.int64))
    return within, valid, closing


def arc_shortfalls(checker: CurveChecker, within: np.ndarray, valid: np.ndarray, closing: np.ndarray) -> np.ndarray:
    """(N,) the clearance shortfall of each goal arc (:func:`goal_arcs`): 0 when valid, inf beyond κ_max."""
    return chain_shortfalls(checker, within, valid, closing[:, None, :], np.ones(len(closing), np.int64))


def chain_shortfalls(checker: CurveChecker, within: np.ndarray, valid: np.ndarray, pieces: np.ndarray,
                     counts: np.ndarray) -> np.ndarray:
    """(N,) the clearance shortfall of each connection (pieces (N, W, PIECE_WIDTH), ``counts`` each):
    0 when valid, inf when there is none within κ_max."""
    out = np.full(len(pieces), np.inf)
    out[valid] = 0.0
    blocked = within & ~valid
    out[blocked] = checker.shortfall_each(pieces[blocked], counts[blocked])
    return out


def connect_trails(checker: CurveChecker, pieces, counts, ends_mm, end_headings, goals_mm, is_reversed,
                    kappa: float, step_mm: float):
    """Where no single arc connected, the shortest path made of a rollout's trail up to one of
    its states and a two- or three-piece connection from there (``arcs``' closed-form family
    with the state's heading fixed) that is valid whole; (rollout, pieces) or None.

    A trail's states are its pieces' starts and its end (``ends_mm``, ``end_headings``)."""
    batch = len(counts)
    stride = max(1, int(np.ceil((counts + 1).sum() / MAX_CONNECTION_STATES)))
    family = ArcsPlanner()
    parts, rows, steps = [], [], []
    for reversed_group in (False, True):
        states = [(r, t) for r in range(batch) if bool(is_reversed[r]) == reversed_group
                  for t in range(0, int(counts[r]) + 1, stride)]
        if not states:
            continue
        group_rows, group_steps = np.asarray(states).T
        at_end = group_steps == counts[group_rows]
        positions = np.where(at_end[:, None], ends_mm[group_rows], pieces[np.minimum(group_steps, len(pieces) - 1),
                                                                      group_rows, :3])
        headings = np.where(at_end[:, None], end_headings[group_rows],
                            pieces[np.minimum(group_steps, len(pieces) - 1), group_rows, 3:6])
        found, per_state = connection_candidates(positions, headings, goals_mm[group_rows[0]], kappa,
                                                 family.first_bends, family.first_fractions,
                                                 family.straight_fractions, checker.ndim == 2)
        parts.append(found)
        rows.append(group_rows[per_state])
        steps.append(group_steps[per_state])
    if not parts:
        return None
    merged = CurveCandidates.concatenate(parts)
    rows, steps = np.concatenate(rows), np.concatenate(steps)
    order = np.argsort(merged.lengths + steps * step_mm, kind="stable")
    for _ in range(MAX_CONNECTION_TRIES):
        index = checker.first_valid(merged.pieces, merged.counts, order) if len(order) else -1
        if index < 0:
            return None
        rollout, step = int(rows[index]), int(steps[index])
        chain = np.vstack([pieces[:step, rollout], merged.pieces[index, :merged.counts[index]]])
        if checker.valid(chain):
            return rollout, chain
        order = order[order != index]          # its trail loses the clearance on the user's grid
    return None
