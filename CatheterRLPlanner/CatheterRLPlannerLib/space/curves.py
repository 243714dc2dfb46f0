"""Curves of bounded curvature: circular arcs and straight runs joined with a continuous heading.

A curve is a chain of **pieces**, each a row of :data:`PIECE_WIDTH` floats in the grid's mm frame
(the grid's voxel axes scaled by its spacing, so lengths and angles are physical):

``start (3), heading t (3, unit), bending direction b (3, unit, normal to t), curvature (1/mm), length (mm)``

A piece's point at arc length s is ``start + t sin(k s)/k + b (1 - cos(k s))/k`` (``start + t s``
when k = 0), its heading ``t cos(k s) + b sin(k s)``. Chains built with :func:`chain_piece` start
each piece where the last ended, at its heading, so every chain is G1 and its curvature is that of
its pieces. 2D maps use the same frame with the third component 0.

Validity is the metrics' rule for a feasible path (inside the grid, linearly interpolated clearance
at least the catheter radius; with a zero radius also the nearest cell free), checked in float64 on
the grid's own clearance map, at every sample of the curve: samples at most ``step_mm`` apart, the same samples a
planner returns and the metrics measure. :class:`CurveChecker` holds one grid's arrays.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from ..anatomy.grid import OccupancyGrid
from ..errors import PlannerInputError

PIECE_WIDTH = 11
# Samples of a checked curve are this far apart at most: the spacing of the brute-force
# reference, and a quarter of a 2 mm voxel.
DEFAULT_CHECK_STEP_MM = 0.5
# The smallest step of the whole-curve certification (mm): a curve that comes within this step
# times the clearance map's Lipschitz bound (about 0.01 mm) of the radius is refused.
MIN_ADVANCE_MM = 0.005
# False checks a curve at its samples alone (each lookup vouching for the samples its clearance
# covers), as before the points between samples were certified: the ablation that
# bench_curve_check.py times. Read when a checker is made.
ALONG_CURVE = True
_STRAIGHT_KAPPA = 1e-12


@numba.njit(cache=True)
def piece_point(piece, s, out):
    """The point of ``piece`` at arc length ``s`` (mm frame) into ``out`` (3,)."""
    k = piece[9]
    if k < _STRAIGHT_KAPPA:
        for a in range(3):
            out[a] = piece[a] + piece[3 + a] * s
    else:
        along = math.sin(k * s) / k
        across = (1.0 - math.cos(k * s)) / k
        for a in range(3):
            out[a] = piece[a] + piece[3 + a] * along + piece[6 + a] * across


@numba.njit(cache=True)
def piece_heading(piece, s, out):
    """The unit heading of ``piece`` at arc length ``s`` into ``out`` (3,)."""
    k = piece[9]
    c, n = math.cos(k * s), math.sin(k * s)
    for a in range(3):
        out[a] = piece[3 + a] * c + piece[6 + a] * n


@numba.njit(cache=True)
def connection_piece(position, heading, goal, kappa_max, piece):
    """The goal-connection arc from a state (mm frame) into ``piece``; False when it needs more than
    kappa_max or more than a half circle (the compiled :func:`arc_to_point` of one state)."""
    d0, d1, d2 = goal[0] - position[0], goal[1] - position[1], goal[2] - position[2]
    distance = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    if distance <= 0.0:
        return False
    cos_theta = (heading[0] * d0 + heading[1] * d1 + heading[2] * d2) / distance
    cos_theta = min(1.0, max(-1.0, cos_theta))
    theta = math.acos(cos_theta)
    if not theta < 0.5 * math.pi:     # as arc_to_point: a heading at 90 degrees or more is refused
        return False
    for a in range(3):
        piece[a] = position[a]
        piece[3 + a] = heading[a]
        piece[6 + a] = 0.0
    if theta < 1e-9:
        piece[9] = 0.0
        piece[10] = distance
        return True
    kappa = 2.0 * math.sin(theta) / distance
    if kappa > kappa_max * (1.0 + 1e-9):
        return False
    a0 = d0 - cos_theta * distance * heading[0]
    a1 = d1 - cos_theta * distance * heading[1]
    a2 = d2 - cos_theta * distance * heading[2]
    norm = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
    if norm > 0.0:        # 0 only for a heading within rounding of the chord: then no bend at all
        piece[6], piece[7], piece[8] = a0 / norm, a1 / norm, a2 / norm
    piece[9] = kappa
    piece[10] = theta * distance / math.sin(theta)
    return True


@numba.njit(cache=True)
def arcs_around_chord(start, goal, kappa_max, levels, planes, planar, u, v):
    """The straight line and the single arcs start -> goal within ``kappa_max`` (mm frame).

    Their start headings are the chord's direction, then, for each of ``levels`` angles up to the
    limit's asin(kappa_max |chord| / 2) (outer loop), one per bending plane: ``planes`` azimuths
    2 pi j / planes around the chord, in the frame ``u``, ``v`` normal to it (2D, ``planar``: the
    two sides of the chord in the map's plane). Returns the arcs that exist, (N, PIECE_WIDTH), in
    that order.
    """
    d0, d1, d2 = goal[0] - start[0], goal[1] - start[1], goal[2] - start[2]
    distance = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    axis = np.zeros(3)
    if distance > 0.0:
        axis[0], axis[1], axis[2] = d0 / distance, d1 / distance, d2 / distance
    theta_max = math.asin(min(1.0, kappa_max * distance / 2.0))
    sides = 2 if planar else planes
    rounds = levels if theta_max > 0.0 else 0
    out = np.empty((1 + rounds * sides, PIECE_WIDTH))
    heading = np.empty(3)
    row = 0
    if connection_piece(start, axis, goal, kappa_max, out[row]):
        row += 1
    for level in range(1, rounds + 1):
        angle = theta_max * level / levels
        c, n = math.cos(angle), math.sin(angle)
        for j in range(sides):
            if planar:
                side = 1.0 if j == 0 else -1.0
                heading[0] = c * axis[0] - n * side * axis[1]
                heading[1] = c * axis[1] + n * side * axis[0]
                heading[2] = c * axis[2]
            else:
                psi = 2.0 * math.pi * j / planes
                for a in range(3):
                    heading[a] = c * axis[a] + n * (math.cos(psi) * u[a] + math.sin(psi) * v[a])
            if connection_piece(start, heading, goal, kappa_max, out[row]):
                row += 1
    return out[:row]


@numba.njit(cache=True)
def connection_chains(starts, headings, bends, kappas, fractions, straight_fractions, goal, kappa_max):
    """Chains from states to ``goal``: a first piece, an optional straight run, then the arc that
    reaches the goal, kept when that arc is within ``kappa_max``.

    From each state h (``starts``/``headings`` (H, 3)), the first piece bends towards ``bends[h, b]``
    ((H, B, 3), unit, normal to the heading) with curvature ``kappas[k]`` (a zero curvature is one
    straight piece, made once with b = 0) for ``fractions[l]`` of the state's distance to the goal;
    the run is ``straight_fractions[r]`` of that distance (none for 0). Rows come in the order
    (r, h, b, k, l), each loop nested in the one before. Returns the chains (N, 3, PIECE_WIDTH, zero
    padded), their piece counts, total lengths and each one's state h.
    """
    n_states, n_bends = bends.shape[0], bends.shape[1]
    # The first pieces and where they end, once for every run length.
    n_first = n_states * n_bends * kappas.shape[0] * fractions.shape[0]
    firsts = np.empty((n_first, PIECE_WIDTH))
    mids = np.empty((n_first, 6))
    first_state = np.empty(n_first, np.int64)
    distances = np.empty(n_states)
    point = np.empty(3)
    tangent = np.empty(3)
    m = 0
    for h in range(n_states):
        d0, d1, d2 = goal[0] - starts[h, 0], goal[1] - starts[h, 1], goal[2] - starts[h, 2]
        distances[h] = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        for b in range(n_bends):
            for k in range(kappas.shape[0]):
                if not (kappas[k] > 0.0 or b == 0):
                    continue
                for l in range(fractions.shape[0]):
                    first = firsts[m]
                    for a in range(3):
                        first[a] = starts[h, a]
                        first[3 + a] = headings[h, a]
                        first[6 + a] = bends[h, b, a]
                    first[9] = kappas[k]
                    first[10] = fractions[l] * distances[h]
                    piece_point(first, first[10], point)
                    piece_heading(first, first[10], tangent)
                    for a in range(3):
                        mids[m, a] = point[a]
                        mids[m, 3 + a] = tangent[a]
                    first_state[m] = h
                    m += 1
    most = straight_fractions.shape[0] * m
    chains = np.empty((most, 3, PIECE_WIDTH))     # every kept row is written whole below
    counts = np.zeros(most, np.int64)
    lengths = np.zeros(most)
    origins = np.zeros(most, np.int64)
    run_end = np.empty(3)
    mid_heading = np.empty(3)
    row = 0
    for r in range(straight_fractions.shape[0]):
        for f in range(m):
            for q in range(PIECE_WIDTH):
                chains[row, 0, q] = firsts[f, q]
            run = straight_fractions[r] * distances[first_state[f]]
            last = 1
            if straight_fractions[r] > 0.0:
                for a in range(3):
                    chains[row, 1, a] = mids[f, a]
                    chains[row, 1, 3 + a] = mids[f, 3 + a]
                    chains[row, 1, 6 + a] = 0.0
                    run_end[a] = mids[f, a] + mids[f, 3 + a] * run
                chains[row, 1, 9] = 0.0
                chains[row, 1, 10] = run
                last = 2
            else:
                for a in range(3):
                    run_end[a] = mids[f, a]
            for a in range(3):
                mid_heading[a] = mids[f, 3 + a]
            if not connection_piece(run_end, mid_heading, goal, kappa_max, chains[row, last]):
                continue          # the row is written again by the next candidate
            for q in range(last + 1, 3):
                for w in range(PIECE_WIDTH):
                    chains[row, q, w] = 0.0
            counts[row] = last + 1
            s = firsts[f, 10]
            lengths[row] = s + run + chains[row, last, 10] if last == 2 else s + chains[row, last, 10]
            origins[row] = first_state[f]
            row += 1
    return chains[:row], counts[:row], lengths[:row], origins[:row]


@numba.njit(cache=True)
def _samples_of(length, step):
    return max(1, int(math.ceil(length / step - 1e-9)))


@numba.njit(cache=True)
def curve_sample_count(pieces, count, step):
    """How many samples :func:`curve_samples` gives a chain (its start and every piece's samples)."""
    total = 1
    for p in range(count):
        total += _samples_of(pieces[p, 10], step)
    return total


@numba.njit(cache=True)
def curve_samples(pieces, count, step):
    """(M, 3) mm-frame samples of a chain: its start, then each piece at ``ceil(L / step)`` equal
    arc-length steps (so no two samples are further apart than ``step`` along the curve)."""
    out = np.empty((curve_sample_count(pieces, count, step), 3))
    point = np.empty(3)
    for a in range(3):
        out[0, a] = pieces[0, a]
    row = 1
    for p in range(count):
        n = _samples_of(pieces[p, 10], step)
        for i in range(1, n + 1):
            piece_point(pieces[p], pieces[p, 10] * i / n, point)
            for a in range(3):
                out[row, a] = point[a]
            row += 1
    return out


@numba.njit(cache=True)
def point_valid_mm(free, clearance, spacing, radius, x, y, z):
    """The point rule at a mm-frame point of a grid (``free``/``clearance`` of shape (n0, n1, n2);
    a 2D map has n2 = 1): inside the grid, with the clearance at least the radius."""
    return _point_clearance_mm(free, clearance, spacing, radius, x, y, z) >= radius


@numba.njit(cache=True)
def _clearance_mm(clearance, i, j, k):
    """The clearance map interpolated linearly at a continuous index inside the grid."""
    n0, n1, n2 = clearance.shape
    bi = min(int(math.floor(i)), n0 - 2) if n0 > 1 else 0
    bj = min(int(math.floor(j)), n1 - 2) if n1 > 1 else 0
    bk = min(int(math.floor(k)), n2 - 2) if n2 > 1 else 0
    wi, wj, wk = i - bi, j - bj, k - bk
    value = 0.0
    for di in range(2 if n0 > 1 else 1):
        fi = wi if di else 1.0 - wi
        for dj in range(2 if n1 > 1 else 1):
            fj = wj if dj else 1.0 - wj
            for dk in range(2 if n2 > 1 else 1):
                fk = wk if dk else 1.0 - wk
                w = fi * fj * fk
                if w != 0.0:
                    value += w * clearance[bi + di, bj + dj, bk + dk]
    return value


@numba.njit(cache=True)
def _point_clearance_mm(free, clearance, spacing, radius, x, y, z):
    """The interpolated clearance at a mm-frame point under the point rule, or -1.0 where the rule
    fails for another reason (outside the grid; a zero radius on an occupied nearest cell)."""
    n0, n1, n2 = free.shape
    i, j, k = x / spacing[0], y / spacing[1], z / spacing[2]
    if i < 0.0 or i > n0 - 1 or j < 0.0 or j > n1 - 1 or k < 0.0 or k > n2 - 1:
        return -1.0
    # With a catheter radius the clearance alone decides, exactly as the metrics judge a path; a
    # zero radius also needs the nearest cell free (a clearance of 0 is not inside an obstacle).
    if radius <= 0.0 and free[int(math.floor(i + 0.5)), int(math.floor(j + 0.5)), int(math.floor(k + 0.5))] == 0:
        return -1.0
    return _clearance_mm(clearance, i, j, k)


@numba.njit(cache=True)
def curve_valid(free, clearance, spacing, radius, certify, pieces, count, step):
    """Whether every point of a chain keeps the point rule (and every sample, :func:`curve_samples`,
    lies in the grid's box).

    Every 16th sample is looked up first, so a blocked curve is often rejected after a few lookups
    wherever along it the obstacle lies. Then the curve is marched from its start, and each lookup
    certifies the stretch of curve within the arc length its clearance margin allows (``certify``:
    the clearance map's Lipschitz bound and the grid's box, :class:`CurveChecker`): no point of it
    is further from the looked-up point than that, so its clearance is at least the radius. The
    next lookup is where that stretch ends, so **every point of the curve is certified**, not only
    its samples; a curve that comes within :data:`MIN_ADVANCE_MM` times the bound of the radius is
    refused. A curve valid here has every sample valid.
    """
    return hinted_curve_valid(free, clearance, spacing, radius, certify, pieces, count, step, -1.0)[0]


@numba.njit(cache=True)
def _fails_at(free, clearance, spacing, radius, piece, s, point):
    piece_point(piece, s, point)
    return _point_clearance_mm(free, clearance, spacing, radius, point[0], point[1], point[2]) < radius


@numba.njit(cache=True)
def hinted_curve_valid(free, clearance, spacing, radius, certify, pieces, count, step, hint):
    """(:func:`curve_valid`, the next hint): the chain is checked first at the sample nearest
    ``hint``, a fraction of its length (none when negative), and a rejected chain gives as the next
    hint the fraction where it failed (a valid one gives ``hint`` back).

    Candidates checked one after another share their entry and target, so they tend to be blocked
    at the same place: looking there first rejects most of them with one lookup. It only adds a
    lookup of one of the chain's own samples, so the answer is unchanged.
    """
    point = np.empty(3)
    total = 0.0
    for p in range(count):
        total += pieces[p, 10]
    if hint >= 0.0 and total > 0.0:
        wanted, base = hint * total, 0.0
        for p in range(count):
            length = pieces[p, 10]
            if wanted <= base + length or p == count - 1:
                n = _samples_of(length, step)
                i = min(n, max(1, int(round((wanted - base) / length * n)))) if length > 0.0 else n
                if _fails_at(free, clearance, spacing, radius, pieces[p], length * i / n, point):
                    return False, hint
                break
            base += length
    for a in range(3):
        point[a] = pieces[0, a]
    value = _point_clearance_mm(free, clearance, spacing, radius, point[0], point[1], point[2])
    if value < radius:
        return False, 0.0
    # What the start vouches for.
    safe_until = _clearance_reach_mm(value, radius, certify[0]) if radius > 0.0 else 0.0
    base = 0.0
    for p in range(count):
        length = pieces[p, 10]
        n = _samples_of(length, step)
        for i in range(16, n + 1, 16):
            if _fails_at(free, clearance, spacing, radius, pieces[p], length * i / n, point):
                return False, (base + length * i / n) / total
        base += length
    if radius <= 0.0:
        # The nearest-cell rule of a zero radius is not Lipschitz: its samples are all it has.
        base = 0.0
        for p in range(count):
            length = pieces[p, 10]
            n = _samples_of(length, step)
            for i in range(1, n + 1):
                if _fails_at(free, clearance, spacing, radius, pieces[p], length * i / n, point):
                    return False, (base + length * i / n) / total
            base += length
        return True, hint
    if certify[4] == 0.0:
        return _samples_valid(free, clearance, spacing, radius, certify, pieces, count, step, safe_until,
                              total, point), hint
    # The whole curve, not only its samples: march from the start, each lookup certifying the arc
    # length its clearance margin covers (the Lipschitz bound), the next lookup where that ends.
    base = 0.0
    for p in range(count):
        length = pieces[p, 10]
        s_local = max(0.0, safe_until - base)
        while s_local < length:
            piece_point(pieces[p], s_local, point)
            value = _point_clearance_mm(free, clearance, spacing, radius, point[0], point[1], point[2])
            if value < radius:
                return False, (base + s_local) / total
            reach = _clearance_reach_mm(value, radius, certify[0])
            if reach < MIN_ADVANCE_MM:
                # Within MIN_ADVANCE_MM x the bound of the radius: refused rather than certified.
                return False, (base + s_local) / total
            s_local += reach
        piece_point(pieces[p], length, point)
        value = _point_clearance_mm(free, clearance, spacing, radius, point[0], point[1], point[2])
        if value < radius:
            return False, min(1.0, (base + length) / total)
        # The grid's box, at every sample (the clearance reach is not clipped by it, so that a
        # curve may start on the box's face): an arc between two samples bulges out of their chord
        # by under kappa step^2 / 8, 1e-3 mm at 0.05 mm^-1.
        n = _samples_of(length, step)
        for i in range(1, n):
            piece_point(pieces[p], length * i / n, point)
            for a in range(3):
                if certify[1 + a] > 0.0 and (point[a] < 0.0 or point[a] > certify[1 + a]):
                    return False, (base + length * i / n) / total
        safe_until = base + length + _clearance_reach_mm(value, radius, certify[0])
        base += length
    return True, hint


@numba.njit(cache=True)
def _samples_valid(free, clearance, spacing, radius, certify, pieces, count, step, safe_until, total, point):
    """The ablation of the whole-curve certification (:data:`ALONG_CURVE` False): every sample keeps
    the rule, each lookup vouching for the samples within its reach and the grid's box, as the check
    did before it certified the points between samples."""
    base = 0.0
    for p in range(count):
        length = pieces[p, 10]
        n = _samples_of(length, step)
        for i in range(1, n + 1):
            s = base + length * i / n
            if s <= safe_until:
                continue
            piece_point(pieces[p], length * i / n, point)
            value = _point_clearance_mm(free, clearance, spacing, radius, point[0], point[1], point[2])
            if value < radius:
                return False
            reach = _clearance_reach_mm(value, radius, certify[0])
            for a in range(3):
                if certify[1 + a] > 0.0:
                    reach = min(reach, max(0.0, point[a]), max(0.0, certify[1 + a] - point[a]))
            safe_until = s + reach
        base += length
    return True


@numba.njit(cache=True)
def _clearance_reach_mm(value, radius, bound):
    """The arc length from a point of clearance ``value`` >= radius over which the clearance stays
    at least the radius, by the map's Lipschitz ``bound``."""
    if value == np.inf or bound <= 0.0:
        return np.inf
    return (value - radius) / bound * (1.0 - 1e-9)


@numba.njit(cache=True, parallel=True)
def curves_valid(free, clearance, spacing, radius, certify, pieces, counts, step):
    """(N,) :func:`curve_valid` of N chains (N, C, PIECE_WIDTH) of ``counts`` pieces each."""
    out = np.zeros(pieces.shape[0], np.bool_)
    for n in numba.prange(pieces.shape[0]):
        out[n] = curve_valid(free, clearance, spacing, radius, certify, pieces[n], counts[n], step)
    return out


@numba.njit(cache=True, parallel=True)
def curves_min_mean(values, clearance, radius, spacing, pieces, counts, step):
    """(N, 2) the smallest and the mean linearly interpolated value of a map at the check samples of
    N chains (N, C, PIECE_WIDTH), the start included; -1 for a chain leaving the grid or with a
    sample whose ``clearance`` is under ``radius`` (looked up as it goes, so such a chain stops early)."""
    out = np.empty((pieces.shape[0], 2))
    n0, n1, n2 = values.shape
    for n in numba.prange(pieces.shape[0]):
        point = np.empty(3)
        low, total, samples = np.inf, 0.0, 0
        failed = False
        for p in range(counts[n]):
            length = pieces[n, p, 10]
            m = _samples_of(length, step)
            for i in range(0 if p == 0 else 1, m + 1):
                piece_point(pieces[n, p], length * i / m, point)
                x, y, z = point[0] / spacing[0], point[1] / spacing[1], point[2] / spacing[2]
                if x < 0.0 or x > n0 - 1 or y < 0.0 or y > n1 - 1 or z < 0.0 or z > n2 - 1 or \
                        _clearance_mm(clearance, x, y, z) < radius:
                    failed = True
                    break
                value = _clearance_mm(values, x, y, z)
                low = min(low, value)
                total += value
                samples += 1
            if failed:
                break
        out[n, 0] = -1.0 if failed else low
        out[n, 1] = -1.0 if failed else total / max(samples, 1)
    return out


@numba.njit(cache=True)
def min_clearance_mm(clearance, spacing, samples):
    """The smallest interpolated clearance at mm-frame samples (N, 3) inside the grid."""
    best = np.inf
    for n in range(samples.shape[0]):
        value = _clearance_mm(clearance, samples[n, 0] / spacing[0], samples[n, 1] / spacing[1],
                              samples[n, 2] / spacing[2])
        best = min(best, value)
    return best


@numba.njit(cache=True, parallel=True)
def curves_shortfall_mm(free, clearance, spacing, radius, pieces, counts, step):
    """(N,) how far N chains (N, C, PIECE_WIDTH) of ``counts`` pieces fall short of the clearance
    rule, in mm^2: the sum over each chain's samples (:func:`curve_samples`) of
    max(0, radius - clearance), times ``step``. A sample outside the rule for another reason (outside
    the grid; a zero radius on an occupied cell) counts as a clearance of -1 mm. It is 0 exactly
    when the chain keeps the rule at every sample, and it shrinks as a blocked chain nears a clear
    one, which makes it a search's guide where validity alone only says no."""
    out = np.zeros(pieces.shape[0])
    for n in numba.prange(pieces.shape[0]):
        samples = curve_samples(pieces[n], counts[n], step)
        total = 0.0
        for m in range(samples.shape[0]):
            value = _point_clearance_mm(free, clearance, spacing, radius, samples[m, 0], samples[m, 1],
                                        samples[m, 2])
            if value < radius:
                total += radius - value
        out[n] = total * step
    return out


@numba.njit(cache=True)
def first_valid_curve(free, clearance, spacing, radius, certify, pieces, counts, order, step):
    """The first index of ``order`` whose chain ``pieces[index, :counts[index]]`` is valid; -1 if none."""
    hint = -1.0
    for position in range(order.shape[0]):
        index = order[position]
        valid, hint = hinted_curve_valid(free, clearance, spacing, radius, certify, pieces[index], counts[index],
                                         step, hint)
        if valid:
            return index
    return -1


# --------------------------------------------------------------------------------------------
# Closed-form pieces (numpy, vectorised over candidates)
# --------------------------------------------------------------------------------------------
def unit(vectors: np.ndarray) -> np.ndarray:
    norms = np.linalg.norm(vectors, axis=-1, keepdims=True)
    return vectors / np.where(norms > 0, norms, 1.0)


def normal_frame(headings: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors u, v normal to each heading (..., 3), with (t, u, v) right-handed."""
    headings = np.asarray(headings, float)
    # The axis least aligned with the heading keeps the cross product well conditioned.
    helper = np.eye(3)[np.argmin(np.abs(headings), axis=-1)]
    u = unit(np.cross(headings, helper))
    v = np.cross(headings, u)
    return u, v


def arc_to_point(starts: np.ndarray, headings: np.ndarray, goal: np.ndarray) -> dict:
    """The one circular arc (or straight run) leaving each start at its heading and ending on ``goal``.

    It lies in the plane of the heading and the chord, with curvature 2 sin(theta) / |chord| and a
    turn of 2 theta, theta the angle between heading and chord. Returns arrays: ``bend`` (unit,
    normal to the heading; zero for a straight run), ``kappa``, ``length``, ``end_heading``, and
    ``ok`` (False where the goal lies behind the heading, theta >= 90 degrees, which would need more
    than a half circle).
    """
    chord = np.asarray(goal, float) - starts
    distance = np.linalg.norm(chord, axis=-1)
    safe = np.where(distance > 0, distance, 1.0)
    cos_theta = np.clip(np.einsum("...a,...a->...", headings, chord) / safe, -1.0, 1.0)
    theta = np.arccos(cos_theta)
    across = chord - cos_theta[..., None] * safe[..., None] * headings
    bend = unit(across)
    straight = theta < 1e-9
    sin_theta = np.sin(theta)
    kappa = np.where(straight, 0.0, 2.0 * sin_theta / safe)
    length = np.where(straight, distance, theta * safe / np.where(straight, 1.0, sin_theta))
    turn = 2.0 * theta
    end_heading = np.cos(turn)[..., None] * headings + np.sin(turn)[..., None] * bend
    bend = np.where(straight[..., None], 0.0, bend)
    return {"bend": bend, "kappa": kappa, "length": length, "end_heading": end_heading,
            "ok": (theta < 0.5 * np.pi) & (distance > 0)}


def advance(starts: np.ndarray, headings: np.ndarray, bends: np.ndarray, kappa: np.ndarray,
            length: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """End points and headings of pieces (vectorised :func:`piece_point` / :func:`piece_heading`)."""
    kappa = np.asarray(kappa, float)
    length = np.asarray(length, float)
    curved = kappa > _STRAIGHT_KAPPA
    safe = np.where(curved, kappa, 1.0)
    along = np.where(curved, np.sin(kappa * length) / safe, length)
    across = np.where(curved, (1.0 - np.cos(kappa * length)) / safe, 0.0)
    ends = starts + headings * along[..., None] + bends * across[..., None]
    end_headings = headings * np.cos(kappa * length)[..., None] + bends * np.sin(kappa * length)[..., None]
    return ends, end_headings


def reverse_pieces(pieces: np.ndarray) -> np.ndarray:
    """The same curve traced from its end back to its start: the pieces in reverse order, each
    starting at its old end with the opposite heading and bending towards the same centre."""
    pieces = np.asarray(pieces, float).reshape(-1, PIECE_WIDTH)
    starts, headings, bends = pieces[:, 0:3], pieces[:, 3:6], pieces[:, 6:9]
    kappa, length = pieces[:, 9], pieces[:, 10]
    ends, end_headings = advance(starts, headings, bends, kappa, length)
    turn = kappa * length
    end_bends = -headings * np.sin(turn)[:, None] + bends * np.cos(turn)[:, None]
    return pack_pieces(ends, -end_headings, end_bends, kappa, length)[::-1].copy()


def pack_pieces(starts, headings, bends, kappa, length) -> np.ndarray:
    """(..., PIECE_WIDTH) rows of pieces from their fields."""
    shape = np.shape(kappa)
    return np.concatenate([np.broadcast_to(starts, shape + (3,)), np.broadcast_to(headings, shape + (3,)),
                           np.broadcast_to(bends, shape + (3,)), np.asarray(kappa, float)[..., None],
                           np.asarray(length, float)[..., None]], axis=-1)


def certification(clearance: np.ndarray, spacing: np.ndarray, region: np.ndarray | None = None) -> np.ndarray:
    """What :func:`curve_valid` certifies samples with: (5,) the Lipschitz bound of the interpolated
    clearance map (mm per mm), the grid's box extent in mm per axis (0 for an axis of one cell), and
    1 to certify the whole curve (0: its samples alone, :data:`ALONG_CURVE`).

    Within a cell, the trilinear interpolant's derivative along axis a is a mean of the cell's edge
    differences along a over the spacing, so its gradient is at most sqrt(sum_a D_a^2), D_a the
    largest edge difference along a over the spacing; the interpolant is continuous across cells, so
    that bounds it everywhere. A Euclidean distance map gives D_a <= 1, but any map is measured.
    ``region``: edges that cross its border are left out (a map made of two parts, one of them
    where no catheter point lies).
    """
    out = np.zeros(5)
    out[4] = 1.0 if ALONG_CURVE else 0.0
    total = 0.0
    for axis in range(clearance.ndim):
        if clearance.shape[axis] > 1:
            # A grid without obstacles has an infinite clearance everywhere (inf - inf is no change).
            with np.errstate(invalid="ignore"):
                steps = np.abs(np.diff(clearance, axis=axis))
            if region is not None:
                steps[np.diff(region, axis=axis)] = 0.0
            largest = float(np.nanmax(steps)) / float(spacing[axis]) if not np.isnan(steps).all() else 0.0
            total += largest * largest
            out[1 + axis] = (clearance.shape[axis] - 1) * float(spacing[axis])
    out[0] = math.sqrt(total)
    return out


class CurveChecker:
    """One grid's arrays for compiled curve checks, and the grid's mm frame.

    The mm frame is the grid's voxel axes times its spacing; it is metric when those axes are
    orthogonal, as on every grid ``build_grid``, ``slice2d`` and ``coarsened`` make (checked here).
    """

    def __init__(self, grid: OccupancyGrid, step_mm: float = DEFAULT_CHECK_STEP_MM):
        axes = np.asarray(grid.index_to_ras, float)[:3, :grid.ndim] / grid.spacing_mm
        if np.abs(axes.T @ axes - np.eye(grid.ndim)).max() > 1e-6:
            raise PlannerInputError("curvature-constrained planning needs a grid with orthogonal voxel axes; "
                                    "resample the grid (catheter-rl-planner grid builds RAS-aligned ones)")
        self.grid = grid
        self.ndim = grid.ndim
        self.step_mm = float(step_mm)
        to3 = (lambda a: a[..., None]) if grid.ndim == 2 else (lambda a: a)
        self.free = np.ascontiguousarray(to3(grid.free).astype(np.uint8))
        self.clearance = np.ascontiguousarray(to3(np.asarray(grid.clearance_mm, np.float64)))
        spacing = np.ones(3)
        spacing[:grid.ndim] = grid.spacing_mm
        self.spacing = spacing
        self.radius_mm = float(grid.catheter_radius_mm)
        self.certify = certification(self.clearance, spacing)
        self._nogo = None
        self._raised: dict[float, "CurveChecker"] = {}

    @property
    def nogo(self) -> np.ndarray:
        """The grid's clearance to the no-go structures beyond their margins (float64, as ``clearance``)."""
        if self._nogo is None:
            to3 = (lambda a: a[..., None]) if self.ndim == 2 else (lambda a: a)
            self._nogo = np.ascontiguousarray(to3(np.asarray(self.grid.nogo_clearance(), np.float64)))
        return self._nogo

    def raised(self, extra_mm: float) -> "CurveChecker":
        """A checker that asks ``extra_mm`` more clearance from the no-go structures (not from the
        brain boundary): its map is min(clearance, no-go clearance - extra), exactly the clearance of
        margins raised by ``extra_mm``. Kept per value."""
        extra_mm = float(extra_mm)
        if extra_mm not in self._raised:
            other = object.__new__(CurveChecker)
            other.__dict__.update(self.__dict__)
            other.clearance = np.ascontiguousarray(np.minimum(self.clearance, self.nogo - extra_mm))
            other.free = np.ascontiguousarray((self.free.astype(bool) & (other.clearance >= self.radius_mm))
                                              .astype(np.uint8))
            # The no-go map reads inf beyond its band around the brain (outside the brain, where
            # the map is 0): the step at the band's edge is not one any catheter point sees.
            other.certify = certification(other.clearance, self.spacing, region=np.isfinite(self.nogo))
            other._raised = {}
            self._raised[extra_mm] = other
        return self._raised[extra_mm]

    def nogo_min_mean_each(self, pieces: np.ndarray, counts: np.ndarray) -> np.ndarray:
        """(N, 2) the smallest and mean no-go clearance at the samples of N chains, -1 for a chain
        whose samples do not all keep the clearance (:func:`curves_min_mean`)."""
        pieces = np.ascontiguousarray(pieces, float)
        if not len(pieces):
            return np.zeros((0, 2))
        return curves_min_mean(self.nogo, self.clearance, self.radius_mm, self.spacing, pieces,
                               np.ascontiguousarray(counts, np.int64), self.step_mm)

    def cell_to_mm(self, cell) -> np.ndarray:
        point = np.zeros(3)
        point[:self.ndim] = np.asarray(cell, float) * self.spacing[:self.ndim]
        return point

    def mm_to_ras(self, points_mm: np.ndarray) -> np.ndarray:
        index = np.asarray(points_mm, float)[:, :self.ndim] / self.spacing[:self.ndim]
        return self.grid.index_to_ras_points(index)

    def valid(self, pieces: np.ndarray) -> bool:
        pieces = np.ascontiguousarray(pieces, float).reshape(-1, PIECE_WIDTH)
        return bool(curve_valid(self.free, self.clearance, self.spacing, self.radius_mm, self.certify, pieces,
                                len(pieces), self.step_mm))

    def valid_each(self, pieces: np.ndarray, counts: np.ndarray) -> np.ndarray:
        """(N,) validity of N chains (N, C, PIECE_WIDTH) of ``counts`` pieces each."""
        pieces = np.ascontiguousarray(pieces, float)
        if not len(pieces):
            return np.zeros(0, bool)
        return curves_valid(self.free, self.clearance, self.spacing, self.radius_mm, self.certify, pieces,
                            np.ascontiguousarray(counts, np.int64), self.step_mm)

    def min_clearance_mm(self, pieces: np.ndarray) -> float:
        """The smallest clearance along a chain, at its check samples (a valid chain's are inside)."""
        return float(min_clearance_mm(self.clearance, self.spacing, self.samples_mm(pieces)))

    def shortfall_each(self, pieces: np.ndarray, counts: np.ndarray) -> np.ndarray:
        """(N,) :func:`curves_shortfall_mm` of N chains (N, C, PIECE_WIDTH): 0 for a valid chain."""
        pieces = np.ascontiguousarray(pieces, float)
        if not len(pieces):
            return np.zeros(0)
        return curves_shortfall_mm(self.free, self.clearance, self.spacing, self.radius_mm, pieces,
                                   np.ascontiguousarray(counts, np.int64), self.step_mm)

    def first_valid(self, pieces: np.ndarray, counts: np.ndarray, order: np.ndarray) -> int:
        """The first candidate of ``order`` whose chain is valid; -1 when none is."""
        return int(first_valid_curve(self.free, self.clearance, self.spacing, self.radius_mm, self.certify,
                                     np.ascontiguousarray(pieces, float), np.ascontiguousarray(counts, np.int64),
                                     np.ascontiguousarray(order, np.int64), self.step_mm))

    def samples_mm(self, pieces: np.ndarray) -> np.ndarray:
        pieces = np.ascontiguousarray(pieces, float).reshape(-1, PIECE_WIDTH)
        return curve_samples(pieces, len(pieces), self.step_mm)

    def inward_normal_mm(self, cell, window: int = 4) -> np.ndarray | None:
        """The unit inward normal of the brain surface near ``cell`` (:func:`inward_normal_mm`)."""
        return inward_normal_mm(self.grid, cell, window)


def inward_normal_mm(grid, cell, window: int = 4) -> np.ndarray | None:
    """The unit inward normal of the brain surface near ``cell`` (the grid's mm frame, 3 components):
    the gradient of the brain mask smoothed over a few voxels. None on a grid without a brain mask or
    deep inside it."""
    mask = grid.masks.get("outside_brain")
    if mask is None:
        return None
    from scipy import ndimage

    ndim = grid.ndim
    cell = np.asarray(cell, int)
    lo = np.maximum(cell - window, 0)
    hi = np.minimum(cell + window + 1, grid.shape)
    brain = (~mask[tuple(slice(a, b) for a, b in zip(lo, hi))]).astype(float)
    smooth = ndimage.gaussian_filter(brain, sigma=1.5, mode="nearest")
    centre = tuple(cell - lo)
    gradient = np.array([np.gradient(smooth, axis=a)[centre] for a in range(ndim)]) / grid.spacing_mm[:ndim]
    if not np.linalg.norm(gradient) > 1e-9:
        return None
    normal = np.zeros(3)
    normal[:ndim] = gradient / np.linalg.norm(gradient)
    return normal
