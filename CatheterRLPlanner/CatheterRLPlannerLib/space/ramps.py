"""Curvature-continuous curves: a chain's curvature ramped at a bounded rate, and its end reconnected.

A steerable needle such as the programmable bevel-tip needle cannot change its curvature at once:
the offset of its segments that sets the curvature changes at a finite rate while it advances. For
a device with a rate bound sigma (1/mm^2) a curve is described by its **curvature vector** k(s) in
a rotation-minimising (Bishop) frame (u, v) carried along the curve, k = (k1, k2): a constant k is
a circular arc, and |dk/ds| <= sigma is the rate bound (for a planar curve, |dkappa/ds|). The
curve starts straight: k = 0 at the entry and over the device's straight entry (the guide at the
burr hole).

:func:`ramp_chains` turns a planner's G1 chain of arcs (:mod:`.curves`; its curvature jumps at
every joint) into such a curve:

* the chain's pieces become commands (k1, k2, length) in the Bishop frame;
* the curvature ramps linearly from 0 to the first piece's after the straight entry, and from each
  piece's to the next over |dk| / sigma, centred on their joint (so the curve stays within about
  |dk| L^2 / 24 of the chain, L the ramp's length);
* the last piece's curvature and length are solved again (Newton's method) so that the curve ends
  exactly on the target, with |k| <= kappa_max.

The result is a chain of pieces again, so every check of :mod:`.curves` applies unchanged: the
profile is integrated in cells of ``sub_mm`` aligned along the insertion, each an arc of the
profile's mean curvature over the cell (cells of equal curvature merged), which keeps the curve
within sigma L sub_mm^2 / 24 of the continuous ramp. :func:`profile_of` gives the continuous
profile (knot depths, k1, k2 and the entry's frame) that the device's controller tracks. A chain
whose ramps do not fit between its joints, or whose reconnection fails or needs more than
kappa_max, is refused. :func:`connect_profile` is the same reconnection from a state whose
curvature is already under way (the lattice's goal connections).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .curves import PIECE_WIDTH, connection_piece

# The ramps' sub-arcs are at most this long (mm): the curves' check step, so that finite differences
# of the samples see the ramp, not its steps (1 mm sub-arcs sampled every 0.25 mm measure twice the
# rate), and the midpoint rule keeps the curve within 0.001 mm of the continuous ramp.
RAMP_SUB_MM = 0.5
# The reconnection ends within this of the target (mm), or the chain is refused.
RECONNECT_TOLERANCE_MM = 1e-6
_NEWTON_ITERATIONS = 25
_TINY_KAPPA = 1e-12
_SHORTEST_MM = 1e-7
PROFILE_WIDTH = 3          # a knot of the piecewise-linear profile: depth (mm), k1, k2 (1/mm)
PRIMITIVE_KNOTS = 3        # a ramp towards an aim, then its hold
CONNECTION_KNOTS = 5       # connect_profile's knots at most


@numba.njit(cache=True)
def _frame(t, planar, u, v):
    """A unit normal pair (u, v) of heading t, (t, u, v) right-handed; in the plane, u in it and v = z."""
    if planar:
        u[0], u[1], u[2] = -t[1], t[0], 0.0
        norm = math.sqrt(u[0] * u[0] + u[1] * u[1])
        u[0] /= norm
        u[1] /= norm
        v[0], v[1], v[2] = 0.0, 0.0, 1.0
        return
    ax, ay, az = abs(t[0]), abs(t[1]), abs(t[2])
    hx, hy, hz = (1.0, 0.0, 0.0) if ax <= ay and ax <= az else ((0.0, 1.0, 0.0) if ay <= az else (0.0, 0.0, 1.0))
    u[0], u[1], u[2] = t[1] * hz - t[2] * hy, t[2] * hx - t[0] * hz, t[0] * hy - t[1] * hx
    norm = math.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2])
    u[0] /= norm
    u[1] /= norm
    u[2] /= norm
    v[0], v[1], v[2] = t[1] * u[2] - t[2] * u[1], t[2] * u[0] - t[0] * u[2], t[0] * u[1] - t[1] * u[0]


@numba.njit(cache=True)
def _advance(state, k1, k2, h, piece):
    """Move ``state`` (p, t, u, v: 12 floats) along the arc of Bishop curvature (k1, k2) for ``h`` mm;
    when ``piece`` has PIECE_WIDTH slots, the arc is written there."""
    kappa = math.sqrt(k1 * k1 + k2 * k2)
    b = np.zeros(3)
    if kappa > _TINY_KAPPA:
        for a in range(3):
            b[a] = (k1 * state[6 + a] + k2 * state[9 + a]) / kappa
    if piece.shape[0] > 0:
        for a in range(3):
            piece[a] = state[a]
            piece[3 + a] = state[3 + a]
            piece[6 + a] = b[a]
        piece[9] = kappa if kappa > _TINY_KAPPA else 0.0
        piece[10] = h
    if kappa <= _TINY_KAPPA:
        for a in range(3):
            state[a] += state[3 + a] * h
        return
    c, s = math.cos(kappa * h), math.sin(kappa * h)
    ub = state[6] * b[0] + state[7] * b[1] + state[8] * b[2]
    vb = state[9] * b[0] + state[10] * b[1] + state[11] * b[2]
    for a in range(3):
        t = state[3 + a]
        new_b = -t * s + b[a] * c
        state[a] += t * s / kappa + b[a] * (1.0 - c) / kappa
        state[3 + a] = t * c + b[a] * s
        # The frame turns with the bend only: its components along b follow b, those normal to it stay.
        state[6 + a] += ub * (new_b - b[a])
        state[9 + a] += vb * (new_b - b[a])


@numba.njit(cache=True)
def _mean_curvature(knots, count, begin, end, first):
    """The mean (k1, k2) of the piecewise-linear profile (knots[:count]) over [begin, end], looking
    from knot ``first`` on (exactly a constant segment's value within one)."""
    total1, total2 = 0.0, 0.0
    for i in range(first, count - 1):
        a, b = knots[i, 0], knots[i + 1, 0]
        if b <= begin:
            continue
        if a >= end:
            break
        low, high = max(a, begin), min(b, end)
        if high <= low:
            continue
        span = b - a
        f_low, f_high = (low - a) / span, (high - a) / span
        v1a, v1b = knots[i, 1] + f_low * (knots[i + 1, 1] - knots[i, 1]), knots[i, 1] + f_high * (knots[i + 1, 1] - knots[i, 1])
        v2a, v2b = knots[i, 2] + f_low * (knots[i + 1, 2] - knots[i, 2]), knots[i, 2] + f_high * (knots[i + 1, 2] - knots[i, 2])
        total1 += (high - low) * 0.5 * (v1a + v1b)
        total2 += (high - low) * 0.5 * (v2a + v2b)
        if low == begin and high == end and knots[i, 1] == knots[i + 1, 1] and knots[i, 2] == knots[i + 1, 2]:
            return knots[i, 1], knots[i, 2]
    width = end - begin
    return total1 / width, total2 / width


@numba.njit(cache=True)
def _run(state, knots, count, begin, stop, sub_mm, out):
    """Integrate the profile (knots[:count]) from depth ``begin`` (a multiple of ``sub_mm``, where
    ``state`` is) to ``stop`` (the profile's end, or a multiple of ``sub_mm`` before it), in cells of ``sub_mm`` aligned on multiples of it, each an arc of the
    profile's mean curvature over the cell (cells of equal curvature merged into one piece). Pieces go
    to ``out`` when it has rows. Returns the pieces written (-1 when ``out`` is too small).

    Equal cells keep finite differences of the samples true to the rate: two neighbouring cells'
    means differ by at most rate x cell, whatever the profile's knots."""
    end = min(stop, knots[count - 1, 0])
    written = 0
    previous1, previous2 = np.nan, np.nan
    first = 0
    cell = int(round(begin / sub_mm))
    empty = np.zeros(0)
    while True:
        low = cell * sub_mm
        if low >= end - _SHORTEST_MM:
            break
        high = min((cell + 1) * sub_mm, end)
        if end - high <= _SHORTEST_MM:         # a sliver left at the end joins the last cell
            high = end
        while first < count - 2 and knots[first + 1, 0] <= low:
            first += 1
        if (knots[first, 1] == knots[first + 1, 1] and knots[first, 2] == knots[first + 1, 2]
                and knots[first + 1, 0] >= high):
            # Within a constant segment: one arc to its last whole cell (or the end) at once.
            k1, k2 = knots[first, 1], knots[first, 2]
            reach = knots[first + 1, 0]
            high = end if reach >= end - _SHORTEST_MM else max(high, math.floor(reach / sub_mm) * sub_mm)
        else:
            k1, k2 = _mean_curvature(knots, count, low, high, first)
        h = high - low
        if out.shape[0] > 0:
            if written > 0 and k1 == previous1 and k2 == previous2:
                out[written - 1, 10] += h
                _advance(state, k1, k2, h, empty)
            else:
                if written >= out.shape[0]:
                    return -1
                _advance(state, k1, k2, h, out[written])
                written += 1
        else:
            _advance(state, k1, k2, h, empty)
        previous1, previous2 = k1, k2
        cell = int(round(high / sub_mm))
        if high >= end:
            break
    return written


@numba.njit(cache=True)
def _commands(pieces, count, planar, frame_out):
    """The chain's pieces as Bishop commands (count, 3): k1, k2, length; ``frame_out`` gets the start state."""
    state = frame_out
    for a in range(3):
        state[a] = pieces[0, a]
        state[3 + a] = pieces[0, 3 + a]
    u, v = np.empty(3), np.empty(3)
    _frame(pieces[0, 3:6], planar, u, v)
    for a in range(3):          # element by element: a slice assignment compiles numpy's shape errors
        state[6 + a] = u[a]
        state[9 + a] = v[a]
    commands = np.empty((count, 3))
    walk = state.copy()
    for j in range(count):
        kappa = pieces[j, 9]
        # The piece's own start heading and bend, in the frame carried to its start.
        k1 = kappa * (pieces[j, 6] * walk[6] + pieces[j, 7] * walk[7] + pieces[j, 8] * walk[8])
        k2 = kappa * (pieces[j, 6] * walk[9] + pieces[j, 7] * walk[10] + pieces[j, 8] * walk[11])
        if planar:
            k2 = 0.0
        commands[j, 0], commands[j, 1], commands[j, 2] = k1, k2, pieces[j, 10]
        for a in range(3):
            walk[a] = pieces[j, a]
            walk[3 + a] = pieces[j, 3 + a]
        _advance(walk, k1, k2, pieces[j, 10], np.zeros(0))
    return commands


@numba.njit(cache=True)
def _knots(commands, rate, straight_mm, knots, origin):
    """The ramped profile of the commands into ``knots`` ((2 * count + 3) rows), from ``origin``
    (depth, k1, k2: the entry's is 0, 0, 0); returns the knot count, or -1 when a ramp does not fit
    between its joints (or the straight entry is longer than the first piece's room)."""
    count = commands.shape[0]
    n = 0
    knots[n, 0], knots[n, 1], knots[n, 2] = origin[0], origin[1], origin[2]
    n += 1
    depth = origin[0]
    for j in range(count):
        k1, k2, length = commands[j, 0], commands[j, 1], commands[j, 2]
        p1, p2 = (origin[1], origin[2]) if j == 0 else (commands[j - 1, 0], commands[j - 1, 1])
        jump = math.sqrt((k1 - p1) ** 2 + (k2 - p2) ** 2)
        ramp = jump / rate if rate < math.inf else 0.0
        # From the origin the ramp starts after the straight run (its past is fixed); between pieces
        # it is centred on the joint.
        begin = depth + straight_mm if j == 0 else depth - 0.5 * ramp
        if begin < knots[n - 1, 0] - 1e-12:
            return -1
        knots[n, 0], knots[n, 1], knots[n, 2] = begin, p1, p2
        n += 1
        knots[n, 0], knots[n, 1], knots[n, 2] = begin + ramp, k1, k2
        n += 1
        depth += length
        if begin + ramp > depth + 1e-12 and j == count - 1:
            return -1
    if knots[n - 1, 0] > depth + 1e-12:
        return -1
    knots[n, 0], knots[n, 1], knots[n, 2] = depth, commands[count - 1, 0], commands[count - 1, 1]
    return n + 1


@numba.njit(cache=True)
def _tail_end(anchor, anchor_depth, commands, rate, straight_mm, knots, x, planar, sub_mm, end, origin):
    """The end point of the ramped chain whose last command is ``x`` (k1, k2, length), integrated from
    the ``anchor`` state at ``anchor_depth`` (before which the last command changes nothing); False
    when its ramps no longer fit."""
    last = commands.shape[0] - 1
    commands[last, 0], commands[last, 1], commands[last, 2] = x[0], 0.0 if planar else x[1], x[2]
    count = _knots(commands, rate, straight_mm, knots, origin)
    if count < 0 or x[2] <= 0.0:
        return False
    state = anchor.copy()
    _run(state, knots, count, anchor_depth, np.inf, sub_mm, np.zeros((0, 11)))
    end[0], end[1], end[2] = state[0], state[1], state[2]
    return True


@numba.njit(cache=True)
def _solve(jacobian, residual, unknowns, step):
    """step = -J^-1 residual for 2 or 3 unknowns (Cramer's rule; numpy's solver costs seconds of
    compilation); False when J is singular."""
    if unknowns == 2:
        det = jacobian[0, 0] * jacobian[1, 1] - jacobian[0, 1] * jacobian[1, 0]
        if abs(det) < 1e-300:
            return False
        step[0] = -(residual[0] * jacobian[1, 1] - jacobian[0, 1] * residual[1]) / det
        step[1] = -(jacobian[0, 0] * residual[1] - residual[0] * jacobian[1, 0]) / det
        return True
    m = jacobian
    det = (m[0, 0] * (m[1, 1] * m[2, 2] - m[1, 2] * m[2, 1]) - m[0, 1] * (m[1, 0] * m[2, 2] - m[1, 2] * m[2, 0])
           + m[0, 2] * (m[1, 0] * m[2, 1] - m[1, 1] * m[2, 0]))
    if abs(det) < 1e-300:
        return False
    column = np.empty((3, 3))
    for c in range(3):
        for a in range(3):
            for b in range(3):
                column[a, b] = residual[a] if b == c else m[a, b]
        step[c] = -(column[0, 0] * (column[1, 1] * column[2, 2] - column[1, 2] * column[2, 1])
                    - column[0, 1] * (column[1, 0] * column[2, 2] - column[1, 2] * column[2, 0])
                    + column[0, 2] * (column[1, 0] * column[2, 1] - column[1, 1] * column[2, 0])) / det
    return True


@numba.njit(cache=True)
def ramp_chain(pieces, count, goal, rate, straight_mm, kappa_max, planar, sub_mm, out):
    """One G1 chain ``pieces[:count]`` as a ramped chain ending on ``goal`` (mm frame) into ``out``
    (rows of PIECE_WIDTH); returns the rows written, or -1 when it cannot be ramped (module docstring)."""
    start = np.empty(12)
    knots = np.empty((2 * count + 3, PROFILE_WIDTH))
    total = ramp_profile(pieces, count, goal, rate, straight_mm, kappa_max, planar, sub_mm, knots, start)
    if total < 0:
        return -1
    return _run(start, knots, total, 0.0, np.inf, sub_mm, out)


@numba.njit(cache=True)
def connect_profile(state, depth, k1, k2, goal, rate, kappa_max, planar, sub_mm, knots):
    """From a state (p, t, u, v) at ``depth`` (a multiple of ``sub_mm``) with Bishop curvature (k1, k2),
    the ramped connection to ``goal``: the curvature ramps from (k1, k2) at once (its past is fixed),
    to the arc that ends on the goal. Its knots go into ``knots`` (5 rows); returns their count, or -1
    when the goal needs more than a half turn or kappa_max."""
    arc = np.zeros(PIECE_WIDTH)
    if not connection_piece(state[0:3], state[3:6], goal, kappa_max, arc):
        return -1
    commands = np.empty((1, 3))
    # The arc's bend in the state's frame: its Bishop curvature.
    c1 = arc[9] * (arc[6] * state[6] + arc[7] * state[7] + arc[8] * state[8])
    c2 = 0.0 if planar else arc[9] * (arc[6] * state[9] + arc[7] * state[10] + arc[8] * state[11])
    commands[0, 0], commands[0, 1], commands[0, 2] = c1, c2, arc[10]
    origin = np.array([depth, k1, k2])
    return _solve_tail(state, origin, commands, goal, rate, 0.0, kappa_max, planar, sub_mm, knots)


@numba.njit(cache=True)
def primitive_knots(depth, k1, k2, a1, a2, rate, length, knots):
    """The profile of one primitive of ``length`` mm from curvature (k1, k2) at ``depth`` towards aim (a1, a2):
    the curvature moves at ``rate`` until it arrives, and holds there (PRIMITIVE_KNOTS knots)."""
    d1, d2 = a1 - k1, a2 - k2
    jump = math.sqrt(d1 * d1 + d2 * d2)
    reach = jump / rate if rate < math.inf else 0.0
    if reach > length:                       # it gets as far as the rate allows
        f = length / reach
        a1, a2 = k1 + f * d1, k2 + f * d2
        reach = length
    knots[0, 0], knots[0, 1], knots[0, 2] = depth, k1, k2
    knots[1, 0], knots[1, 1], knots[1, 2] = depth + reach, a1, a2
    knots[2, 0], knots[2, 1], knots[2, 2] = depth + length, a1, a2


@numba.njit(cache=True)
def connect_profiles(states, curvature, depth, goal, rate, kappa_max, planar, sub_mm, knots, counts, pieces,
                     piece_counts):
    """:func:`connect_profile` from each of N states (with its curvature and depth) to ``goal``: the
    knots (N, 5, PROFILE_WIDTH) and their counts (-1: none within kappa_max), and the connections
    integrated into ``pieces`` (N, W, PIECE_WIDTH) with their counts (0 when none, or more than W)."""
    walk = np.empty(12)
    for i in range(states.shape[0]):
        counts[i] = connect_profile(states[i], depth[i], curvature[i, 0], curvature[i, 1], goal, rate, kappa_max, planar,
                                    sub_mm, knots[i])
        piece_counts[i] = 0
        if counts[i] > 0:
            walk[:] = states[i]
            piece_counts[i] = max(0, _run(walk, knots[i], counts[i], depth[i], np.inf, sub_mm, pieces[i]))


@numba.njit(cache=True)
def entry_state(position, heading, planar, state):
    """The state (p, t, u, v) at ``position`` with ``heading`` and the frame of :func:`_frame`, into ``state``."""
    u, v = np.empty(3), np.empty(3)
    _frame(heading, planar, u, v)
    for a in range(3):
        state[a], state[3 + a], state[6 + a], state[9 + a] = position[a], heading[a], u[a], v[a]


@numba.njit(cache=True)
def integrate_knots(state, knots, count, begin, sub_mm, out):
    """:func:`_run` for a caller outside this module: the profile's pieces from ``begin`` on into
    ``out`` (``state`` advances to the end); returns the pieces written, -1 when ``out`` is too small."""
    return _run(state, knots, count, begin, np.inf, sub_mm, out)


@numba.njit(cache=True)
def ramp_profile(pieces, count, goal, rate, straight_mm, kappa_max, planar, sub_mm, knots, start):
    """The ramped profile of a G1 chain ending on ``goal``: its knots into ``knots`` ((2 count + 3,
    PROFILE_WIDTH)) and its start state (p, t, u, v) into ``start``; returns the knot count, or -1."""
    commands = _commands(pieces, count, planar, start)
    return _solve_tail(start, np.zeros(3), commands, goal, rate, straight_mm, kappa_max, planar, sub_mm, knots)


@numba.njit(cache=True)
def _solve_tail(start, origin, commands, goal, rate, straight_mm, kappa_max, planar, sub_mm, knots):
    """Newton's method on the last command (module docstring) of ``commands`` from ``start`` at
    ``origin`` (depth, k1, k2); returns the knot count of the solved profile, or -1."""
    count = commands.shape[0]
    if _knots(commands, rate, straight_mm, knots, origin) < 0:
        return -1
    # The last command's ramp begins at its knot 2 * last + 1: the cells before knot 2 * last are fixed.
    last = count - 1
    anchor_depth = max(origin[0], math.floor(knots[2 * last, 0] / sub_mm) * sub_mm)
    anchor = start.copy()
    if anchor_depth > origin[0]:
        _run(anchor, knots, 2 * last + 1, origin[0], anchor_depth, sub_mm, np.zeros((0, 11)))
    x = commands[last].copy()
    # The unknowns: the last command's curvature (k1, and k2 off the plane) and its length (x[2]).
    unknowns = 2 if planar else 3
    end, probe_end, probe = np.empty(3), np.empty(3), np.empty(3)
    jacobian = np.empty((unknowns, unknowns))
    residual, step = np.empty(unknowns), np.empty(unknowns)
    converged = False
    for _ in range(_NEWTON_ITERATIONS):
        if not _tail_end(anchor, anchor_depth, commands, rate, straight_mm, knots, x, planar, sub_mm, end, origin):
            return -1
        norm = 0.0
        for r in range(unknowns):
            residual[r] = end[r] - goal[r]
            norm += residual[r] * residual[r]
        if math.sqrt(norm) <= RECONNECT_TOLERANCE_MM:
            converged = True
            break
        for c in range(unknowns):
            axis = 2 if c == unknowns - 1 else c
            delta = 1e-6 if axis == 2 else 1e-7
            probe[0], probe[1], probe[2] = x[0], x[1], x[2]
            probe[axis] += delta
            if not _tail_end(anchor, anchor_depth, commands, rate, straight_mm, knots, probe, planar, sub_mm,
                             probe_end, origin):
                return -1
            for r in range(unknowns):
                jacobian[r, c] = (probe_end[r] - end[r]) / delta
        if not _solve(jacobian, residual, unknowns, step):
            return -1
        # A step of more than a tenth of kappa_max (or 20 mm of length) is cut back: the ramps are a
        # small change of the chain, and a long Newton step leaves the solution's basin.
        scale = 1.0
        for c in range(unknowns):
            bound = 20.0 if c == unknowns - 1 else 0.1 * max(kappa_max, 1e-6)
            if abs(step[c]) * scale > bound:
                scale = bound / abs(step[c])
        for c in range(unknowns):
            x[2 if c == unknowns - 1 else c] += scale * step[c]
    if not converged:
        return -1
    if math.sqrt(x[0] ** 2 + (0.0 if planar else x[1] ** 2)) > kappa_max * (1.0 + 1e-9):
        return -1
    commands[last, 0], commands[last, 1], commands[last, 2] = x[0], 0.0 if planar else x[1], x[2]
    return _knots(commands, rate, straight_mm, knots, origin)


@numba.njit(cache=True)
def ramp_chains(pieces, counts, goal, rate, straight_mm, kappa_max, planar, sub_mm, width):
    """:func:`ramp_chain` of N chains (N, C, PIECE_WIDTH): (N, width, PIECE_WIDTH) chains, their
    counts (0 where refused) and lengths."""
    n = pieces.shape[0]
    out = np.zeros((n, width, pieces.shape[2]))
    out_counts = np.zeros(n, np.int64)
    lengths = np.full(n, np.inf)
    for i in range(n):
        written = ramp_chain(pieces[i], counts[i], goal, rate, straight_mm, kappa_max, planar, sub_mm, out[i])
        if written > 0:
            out_counts[i] = written
            lengths[i] = out[i, :written, 10].sum()
    return out, out_counts, lengths


def straight_entry_cells_mm(device, sub_mm: float = RAMP_SUB_MM) -> float:
    """The device's straight entry in whole cells of the ramps' integration: a little longer than
    asked, never shorter, so that searches and rollouts start their ramps on a cell boundary."""
    return math.ceil(device.straight_entry_mm / sub_mm - 1e-9) * sub_mm


def ramp_width(counts: np.ndarray, kappa_max: float, rate: float, straight_mm: float, sub_mm: float = RAMP_SUB_MM,
               ) -> int:
    """Rows enough for any ramped chain of at most ``counts.max()`` pieces: each ramp spans at most
    2 kappa_max / rate in sub-arcs of ``sub_mm``, and each piece adds a straight run, a ramp and a hold."""
    per_ramp = 1 if rate == math.inf else int(math.ceil(2.0 * kappa_max / rate / sub_mm)) + 1
    return int(counts.max(initial=1)) * (per_ramp + 2) + 2


def ramp(pieces: np.ndarray, goal_mm: np.ndarray, device, planar: bool, sub_mm: float = RAMP_SUB_MM
         ) -> np.ndarray | None:
    """One chain (C, PIECE_WIDTH) ramped for ``device`` to end on ``goal_mm``; None when it cannot be."""
    pieces = np.ascontiguousarray(pieces, float)[None]
    counts = np.array([len(pieces[0])], np.int64)
    out, out_counts, _ = ramp_chains(pieces, counts, np.asarray(goal_mm, float), device.rate_per_mm2,
                                     float(device.straight_entry_mm), float(device.kappa_max_per_mm), bool(planar),
                                     float(sub_mm), ramp_width(counts, device.kappa_max_per_mm, device.rate_per_mm2,
                                                               device.straight_entry_mm, sub_mm))
    return out[0, :out_counts[0]].copy() if out_counts[0] > 0 else None


def profile_of(pieces: np.ndarray, goal_mm: np.ndarray, device, planar: bool, sub_mm: float = RAMP_SUB_MM
               ) -> dict | None:
    """The continuous curvature profile of the G1 chain ``pieces`` ramped as :func:`ramp` ramps it:
    knot depths (mm), the Bishop curvature (k1, k2; 1/mm) at each, linear between them, and the
    frame (u, v) at the entry in the chain's mm frame; None when it cannot be ramped."""
    pieces = np.ascontiguousarray(pieces, float)
    knots = np.empty((2 * len(pieces) + 3, PROFILE_WIDTH))
    start = np.empty(12)
    count = ramp_profile(pieces, len(pieces), np.asarray(goal_mm, float), device.rate_per_mm2,
                         float(device.straight_entry_mm), float(device.kappa_max_per_mm), bool(planar), float(sub_mm),
                         knots, start)
    if count < 0:
        return None
    return {"depth_mm": knots[:count, 0].copy(), "k1_per_mm": knots[:count, 1].copy(),
            "k2_per_mm": knots[:count, 2].copy(), "u_mm": start[6:9].copy(), "v_mm": start[9:12].copy()}
