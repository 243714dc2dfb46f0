"""The lattice search for a device whose curvature changes at a bounded rate: states carry the curvature.

The search of :mod:`.lattice` with one more state variable. A node is a continuous tip state
(position, heading and the rotation-minimising frame u, v in the grid's mm frame), its curvature
vector (k1, k2) in that frame, and its depth along the path. A child follows one **ramped
primitive** of ``primitive_mm``: the curvature moves towards one of the **aims** (zero, or each of
the curvature levels towards each of ``bends`` directions of the frame; 2D: left or right) at the
device's rate, and holds there once it arrives, so every path's curvature is continuous and its
rate within the bound by construction (:mod:`..space.ramps` integrates it in 0.5 mm cells). The
goal connection from a node ramps from the node's curvature to the arc that ends on the target,
solved by Newton's method (:func:`..space.ramps.connect_profile`).

The **resolution** is the duplicate rule of :mod:`.lattice` with the curvature added to the key: a
child whose (voxel, heading bin, curvature bin) was already reached by a path at most as long is
dropped. The curvature bin is the nearest aim, read in a frame fixed by the heading (the frame a
path carries depends on its history; the curvature vector itself does not). When the open list
empties without a path, no path of this resolution exists.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numba import types
from numba.typed import Dict

from ..space.curves import PIECE_WIDTH, curve_valid
from ..space.ramps import CONNECTION_KNOTS, PRIMITIVE_KNOTS, PROFILE_WIDTH, connect_profile, entry_state, integrate_knots, primitive_knots
from .heap import heap_pop, heap_push, new_heap
from .lattice_keys import (EXHAUSTED, FOUND_OPTIMAL, OUT_OF_BUDGET, bend_direction, clock_s, final_outcome, free_voxel,
                           grown, heading_bin, over_budget)

STATE = 12                  # p, t, u, v


@numba.njit(cache=True)
def aim_curvature(aim, kappas, bends, planar):
    """The Bishop curvature (k1, k2) of aim ``aim``: 0 is straight, then each level's ``bends``
    directions (2D: left, right)."""
    if aim == 0:
        return 0.0, 0.0
    level = (aim - 1) // bends
    b = (aim - 1) % bends
    kappa = kappas[level]
    if planar:
        return (kappa if b == 0 else -kappa), 0.0
    angle = 2.0 * math.pi * b / bends
    return kappa * math.cos(angle), kappa * math.sin(angle)


@numba.njit(cache=True)
def curvature_bin(state, k1, k2, kappas, bends, planar):
    """The nearest aim to the curvature vector k1 u + k2 v, in the frame bend_direction fixes for the heading."""
    magnitude = math.sqrt(k1 * k1 + k2 * k2)
    best, best_gap = 0, magnitude
    for level in range(kappas.shape[0]):
        gap = abs(magnitude - kappas[level])
        if gap < best_gap:
            best, best_gap = level + 1, gap
    if best == 0:
        return 0
    world = np.empty(3)
    for a in range(3):
        world[a] = k1 * state[6 + a] + k2 * state[9 + a]
    if planar:
        left = np.empty(3)
        bend_direction(state[3:6], 0, 2, True, left)
        side = 0 if world[0] * left[0] + world[1] * left[1] >= 0.0 else 1
        return 1 + (best - 1) * bends + side
    u, v = np.empty(3), np.empty(3)
    bend_direction(state[3:6], 0, 4, False, u)
    bend_direction(state[3:6], 1, 4, False, v)
    angle = math.atan2(world[0] * v[0] + world[1] * v[1] + world[2] * v[2],
                       world[0] * u[0] + world[1] * u[1] + world[2] * u[2])
    b = int(round(angle / (2.0 * math.pi) * bends)) % bends
    return 1 + (best - 1) * bends + b


@numba.njit(cache=True)
def ramped_lattice_search(free, clearance, spacing, radius, certify, step, goal, starts, start_depth, kappa_max,
                          kappas, bends, primitive, planar, bins, max_length, max_expansions, max_nodes,
                          time_budget_s, incumbent_cost, rate, sub_mm):
    """The search of the module docstring from ``starts`` (S, STATE) at ``start_depth`` (straight so
    far). Returns (outcome, best cost, best node, its connection knots (5, PROFILE_WIDTH) and their
    count, parents, aims, states, curvatures, depths, expansions, nodes)."""
    aims = 1 + kappas.shape[0] * bends
    capacity = min(max_nodes, max(1024, 2 * starts.shape[0]))
    state = np.zeros((capacity, STATE))
    curvature = np.zeros((capacity, 2))
    depth = np.zeros(capacity)
    parent = np.full(capacity, -1, np.int64)
    aim_of = np.full(capacity, -1, np.int32)
    best_at = Dict.empty(key_type=types.int64, value_type=types.float64)
    keys, secondary, items, size = new_heap()
    nodes = 0
    started = clock_s()
    for i in range(starts.shape[0]):
        if nodes >= max_nodes:
            break
        state[nodes] = starts[i]
        depth[nodes] = start_depth
        dx = goal - starts[i, 0:3]
        keys, secondary, items, size = heap_push(keys, secondary, items, size,
                                                 start_depth + math.sqrt(np.sum(dx * dx)), 0.0, nodes)
        nodes += 1
    best_cost = incumbent_cost
    best_node = -1
    best_knots = np.zeros((CONNECTION_KNOTS, PROFILE_WIDTH))
    best_count = 0
    knots = np.zeros((CONNECTION_KNOTS, PROFILE_WIDTH))
    pknots = np.zeros((PRIMITIVE_KNOTS, PROFILE_WIDTH))
    cells = int(math.ceil(max(primitive, max_length) / sub_mm)) + 4
    pieces = np.zeros((cells, PIECE_WIDTH))
    walk = np.zeros(STATE)
    expansions = 0
    outcome = EXHAUSTED
    truncated = nodes < starts.shape[0]
    while size > 0:
        node, size = heap_pop(keys, secondary, items, size)
        g = depth[node]
        d = goal - state[node, 0:3]
        if g + math.sqrt(np.sum(d * d)) >= best_cost - 1e-9:
            outcome = FOUND_OPTIMAL if best_node >= 0 or incumbent_cost < np.inf else EXHAUSTED
            size = np.int64(0)
            break
        if over_budget(expansions, max_expansions, started, time_budget_s):
            outcome = OUT_OF_BUDGET
            break
        expansions += 1
        # The goal connection: ramp from this node's curvature to the arc that ends on the target.
        count = connect_profile(state[node], g, curvature[node, 0], curvature[node, 1], goal, rate, kappa_max, planar,
                                sub_mm, knots)
        if count > 0:
            total = knots[count - 1, 0]
            if total < best_cost - 1e-9 and total <= max_length:
                walk[:] = state[node]
                written = integrate_knots(walk, knots, count, g, sub_mm, pieces)
                if written > 0 and curve_valid(free, clearance, spacing, radius, certify, pieces, np.int64(written),
                                               step):
                    best_cost = total
                    best_node = node
                    best_knots[:count] = knots[:count]
                    best_count = count
        if g + primitive > max_length:
            continue
        for aim in range(aims):
            if nodes >= max_nodes:
                truncated = True      # a child was dropped: an empty open list proves nothing
                break
            if nodes >= capacity:
                capacity = min(max_nodes, 2 * capacity)
                state = grown(state, capacity)
                curvature = grown(curvature, capacity)
                depth = grown(depth, capacity)
                parent = grown(parent, capacity)
                aim_of = grown(aim_of, capacity)
            a1, a2 = aim_curvature(aim, kappas, bends, planar)
            primitive_knots(g, curvature[node, 0], curvature[node, 1], a1, a2, rate, primitive, pknots)
            state[nodes] = state[node]
            written = integrate_knots(state[nodes], pknots, PRIMITIVE_KNOTS, g, sub_mm, pieces)
            g_child = g + primitive
            d = goal - state[nodes, 0:3]
            if written <= 0 or g_child + math.sqrt(np.sum(d * d)) >= best_cost - 1e-9:
                continue
            voxel = free_voxel(state[nodes, 0:3], spacing, free)
            if voxel < 0:
                continue
            c1, c2 = pknots[2, 1], pknots[2, 2]
            key = ((voxel * (6 * bins * bins) + heading_bin(state[nodes, 3:6], bins, planar)) * aims
                   + curvature_bin(state[nodes], c1, c2, kappas, bends, planar))
            known = best_at.get(key, np.inf)
            if g_child >= known - 1e-9:
                continue
            if not curve_valid(free, clearance, spacing, radius, certify, pieces, np.int64(written), step):
                continue
            best_at[key] = g_child
            curvature[nodes, 0], curvature[nodes, 1] = c1, c2
            depth[nodes] = g_child
            parent[nodes] = node
            aim_of[nodes] = aim
            keys, secondary, items, size = heap_push(keys, secondary, items, size,
                                                     g_child + math.sqrt(np.sum(d * d)), -g_child, nodes)
            nodes += 1
    outcome = final_outcome(outcome, best_node, incumbent_cost, truncated)
    return (outcome, best_cost, best_node, best_knots, best_count, parent[:nodes].copy(), aim_of[:nodes].copy(),
            state[:nodes].copy(), curvature[:nodes].copy(), depth[:nodes].copy(), expansions, nodes)


def start_states(entry_mm: np.ndarray, headings: np.ndarray, straight_mm: float, planar: bool) -> np.ndarray:
    """(H, STATE): at the end of the straight entry along each heading, with the frame of the heading."""
    states = np.zeros((len(headings), STATE))
    for index, heading in enumerate(headings):
        entry_state(entry_mm + straight_mm * heading, heading, planar, states[index])
    return states


def ramped_chain(node: int, connection: np.ndarray, parents, aims, states, curvatures, depths, kappas, bends: int,
                 planar: bool, rate: float, primitive: float, sub_mm: float):
    """The pieces and the profile knots from the start to ``node``, then its goal connection; and the
    start node's state."""
    lineage = []
    while node >= 0:
        lineage.append(node)
        node = int(parents[node])
    lineage.reverse()
    pieces, knots = [], [np.array([[depths[lineage[0]], 0.0, 0.0]])]
    walk = states[lineage[0]].copy()
    out = np.zeros((int(math.ceil(max(primitive, connection[-1, 0] - connection[0, 0]) / sub_mm)) + 4, PIECE_WIDTH))
    for child in lineage[1:]:
        origin = int(parents[child])
        a1, a2 = aim_curvature(int(aims[child]), kappas, bends, planar)
        primitive_knots_out = np.zeros((PRIMITIVE_KNOTS, PROFILE_WIDTH))
        primitive_knots(depths[origin], curvatures[origin, 0], curvatures[origin, 1], a1, a2, rate, primitive,
                        primitive_knots_out)
        written = integrate_knots(walk, primitive_knots_out, PRIMITIVE_KNOTS, depths[origin], sub_mm, out)
        pieces.append(out[:written].copy())
        knots.append(primitive_knots_out[1:])
    written = integrate_knots(walk, connection, len(connection), connection[0, 0], sub_mm, out)
    pieces.append(out[:written].copy())
    knots.append(connection[1:])
    return np.vstack(pieces), np.vstack(knots), states[lineage[0]].copy()
