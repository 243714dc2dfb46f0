"""A curvature-bounded steering MDP: the catheter's own kinematics as the action space.

This goes beyond the paper. Its grid MDP (:mod:`.env`) moves between neighbouring cells, so a path
can turn by 45 degrees in one cell, and the curvature limit only enters through the turn penalty
beta. Here the catheter tip is a point with a heading that advances ``step_voxels`` of arc per
step, and every action is a bend of bounded curvature:

* 2D: go straight, or bend left or right at each fraction of ``kappa_max_per_mm`` in
  ``bend_levels`` (5 actions with the default levels 0.5 and 1);
* 3D: go straight, or bend towards one of the six grid axis directions (projected onto the plane
  normal to the heading) at each level (13 actions). A direction within 20 degrees of the heading
  has no stable projection and is masked.

Each step follows the exact circular arc, so every trajectory the policy produces has curvature at
most ``kappa_max_per_mm`` by construction: the catheter's limit is a property of the action space,
not a reward to trade.

An action is admissible when the arc stays inside the grid with clearance >= the catheter radius
(the grid's clearance map, interpolated linearly) and in free cells, sampled at quarter steps. Taking a masked
action ends the episode as a failure, as does the step limit. The episode succeeds (``terminated``)
when the step's chord passes within the goal radius
(``goal_tolerance_mm``, at least one voxel) of the target's centre. Failures are reported as
``truncated``: the episode ended without reaching the target, and no value is bootstrapped past it.

With ``connect_goal`` the episode also succeeds as soon as the one arc from the tip to the target
is within the episode's limit and keeps the clearance: the GA3C planner's goal connection, so a
policy is trained for the success its plans are judged by.

Reward (eq. 11's terms, with the curvature in place of the cell turn and progress in place of the
distance): ``+kw`` on reaching the target, ``-kw - (k2 e + k_bend + kobst) D`` on a failure, otherwise
``k_progress (D - D') - k2 exp(alpha / pi) - k_bend (kappa / kappa_max)^2 - kobst [clearance - radius
<= 1 voxel]`` where D and D' are the distances to the target (voxels) before and after the step and
alpha the angle between the step's chord and the direction to the target. The paper's ``-k1 D``
charges every step by the distance left; with terminal failures that makes dying early cheaper
than a long way round, so progress (a potential difference: its sum is the same on every path)
takes its place, and a failure costs more than the worst per-step costs of a straight way on. The
bend cost is convex, so a turn spread over many gentle steps costs less than the same turn taken
sharply: the policy is paid for low curvature, not for few turns.

Episodes: start and target cells are drawn as in the grid MDP; the initial heading is drawn
uniformly within ``heading_cone_deg`` of the direction to the target (a planner sets it, see
:class:`~CatheterRLPlannerLib.planning.ga3c_planner.GA3CPlanner`).

Observation: the egocentric patch around the agent's nearest cell (as the grid MDP) and a vector:
unit direction to the target, distance / 100 mm, heading, the tip's offset from its cell's centre
(voxels), previous action one-hot, and per action the look-ahead: how many of the next
``lookahead_steps`` steps the tip survives holding that bend, as a fraction, and the aim: the
cosine between the heading after the bend and the direction to the target from there (-1 for an
inadmissible bend). A tip that can only
bend a little has to start avoiding an obstacle long before it, and the one-step mask cannot see
that far. Positions are continuous grid indices; distances and angles are
physical (mm).
"""

from __future__ import annotations

import math
from typing import Sequence

import numba
import numpy as np

from ..anatomy.grid import OccupancyGrid
from ..errors import PlannerInputError
from ..space.curves import PIECE_WIDTH, connection_piece, piece_point
from ..space.validity import clearance_at_index, point_free
from .env_base import (BatchedEnvironmentBase, EnvConfig, copy_patch, next_random, record_idle, record_step,
                       seed_state, steering_actions, unflatten_padded, write_direction)

_DEGENERATE_COS = math.cos(math.radians(20.0))
_ARC_SAMPLES = 4
# The device features' scales: a full bend of 0.1 rad per step (0.05 mm^-1 over a 2 mm step) and a
# 2 mm radius read as 1.
DEVICE_TURN_SCALE = 0.1
DEVICE_RADIUS_SCALE_MM = 2.0
# With ``hard_starts``, how many times an episode is drawn before one whose start already connects is kept.
HARD_START_DRAWS = 16
# The slots of ``device_params``, the one float array the compiled kernels get for the device and the
# reset: the curvature range drawn at reset (mm^-1), the step (mm), how many device features the
# observation carries (0 or 2), the features' scales, and how many times a reset may draw an episode.
(DP_KAPPA_LOW, DP_KAPPA_HIGH, DP_STEP_MM, DP_DEVICE_FEATURES, DP_TURN_SCALE, DP_RADIUS_SCALE_MM,
 DP_RESET_DRAWS) = range(7)


# --------------------------------------------------------------------------------------------
# Compiled kernels (physical frame: mm; positions in unpadded continuous grid indices)
@numba.njit(cache=True)
def _bend_direction(ndim, a0, a1, a2, h0, h1, h2):
    """(ok, unit bend direction normal to the heading); not ok when the axis is too close to it."""
    if ndim == 2:
        return True, -a0 * h1, a0 * h0, 0.0
    along = a0 * h0 + a1 * h1 + a2 * h2
    if abs(along) > _DEGENERATE_COS:
        return False, 0.0, 0.0, 0.0
    b0, b1, b2 = a0 - along * h0, a1 - along * h1, a2 - along * h2
    norm = math.sqrt(b0 * b0 + b1 * b1 + b2 * b2)
    return True, b0 / norm, b1 / norm, b2 / norm


@numba.njit(cache=True)
def _arc_table(fractions, kappa_max, step_mm, samples):
    """(A, samples, 4): per action and sample along a step (at arc length ``step_mm * (sample + 1) /
    samples``) the arc's advance along the heading and across it (mm), and the cosine and sine of
    its turn. Every arc of one action and step length is the same circle, so its trigonometry is
    computed once per environment and curvature limit, not at every sample of every look-ahead."""
    table = np.empty((fractions.shape[0], samples, 4))
    _fill_arc_table(table, fractions, kappa_max, step_mm)
    return table


@numba.njit(cache=True)
def _fill_arc_table(table, fractions, kappa_max, step_mm):
    """:func:`_arc_table` into ``table`` (A, samples, 4)."""
    samples = table.shape[1]
    for a in range(fractions.shape[0]):
        kappa = fractions[a] * kappa_max
        for sample in range(1, samples + 1):
            arc_mm = step_mm * sample / samples
            if kappa > 0.0:
                angle = kappa * arc_mm
                table[a, sample - 1, 0] = math.sin(angle) / kappa
                table[a, sample - 1, 1] = (1.0 - math.cos(angle)) / kappa
                table[a, sample - 1, 2] = math.cos(angle)
                table[a, sample - 1, 3] = math.sin(angle)
            else:
                table[a, sample - 1, 0] = arc_mm
                table[a, sample - 1, 1] = 0.0
                table[a, sample - 1, 2] = 1.0
                table[a, sample - 1, 3] = 0.0


@numba.njit(cache=True)
def _arc_admissible(a, fractions, axes, arc_table, first_sample, ndim, x0, x1, x2, h0, h1, h2, s0, s1, s2,
                    occupancy, clearance, offset, ps0, ps1, ps2, pad, clip_mm, radius_mm, sure_free):
    """Action ``a``'s arc from the tip (x, heading h; spacing s): (clear at its samples from
    ``first_sample`` on, the last being the step's end; the end position; the end heading)."""
    b0, b1, b2 = 0.0, 0.0, 0.0
    if fractions[a] > 0.0:
        ok, b0, b1, b2 = _bend_direction(ndim, axes[a, 0], axes[a, 1], axes[a, 2], h0, h1, h2)
        if not ok:
            return False, x0, x1, x2, h0, h1, h2
    y0, y1, y2, g0, g1, g2 = x0, x1, x2, h0, h1, h2
    for sample in range(first_sample, arc_table.shape[1]):
        along, across = arc_table[a, sample, 0], arc_table[a, sample, 1]
        c, s = arc_table[a, sample, 2], arc_table[a, sample, 3]
        y0 = x0 + (along * h0 + across * b0) / s0
        y1 = x1 + (along * h1 + across * b1) / s1
        g0 = c * h0 + s * b0
        g1 = c * h1 + s * b1
        if ndim == 3:
            y2 = x2 + (along * h2 + across * b2) / s2
            g2 = c * h2 + s * b2
        else:
            y2, g2 = 0.0, 0.0
        norm = math.sqrt(g0 ** 2 + g1 ** 2 + g2 ** 2)
        g0, g1, g2 = g0 / norm, g1 / norm, g2 / norm
        if not point_free(occupancy, clearance, offset, ps0, ps1, ps2, pad, ndim, y0, y1, y2, clip_mm, radius_mm,
                        sure_free):
            return False, y0, y1, y2, g0, g1, g2
    return True, y0, y1, y2, g0, g1, g2


@numba.njit(cache=True)
def _connects(ndim, x0, x1, x2, h0, h1, h2, target, s0, s1, s2, kappa_max, occupancy, clearance, offset, ps0, ps1,
              ps2, pad, clip_mm, radius_mm, sure_free):
    """Whether the one arc from the tip (x, heading h) to the target is within ``kappa_max`` (and
    less than a half circle) and keeps the clearance at samples a quarter voxel apart: the
    planner's goal connection (planning.ga3c_planner)."""
    spacing = np.array([s0, s1, s2 if ndim == 3 else 1.0])
    position = np.array([x0 * spacing[0], x1 * spacing[1], x2 * spacing[2] if ndim == 3 else 0.0])
    goal = np.zeros(3)
    for axis in range(ndim):
        goal[axis] = target[axis] * spacing[axis]
    piece = np.empty(PIECE_WIDTH)
    if not connection_piece(position, np.array([h0, h1, h2]), goal, kappa_max, piece):
        return False
    voxel = (s0 + s1 + (s2 if ndim == 3 else 0.0)) / ndim
    samples = max(1, int(math.ceil(piece[10] / (0.25 * voxel))))
    point = np.empty(3)
    for n in range(1, samples + 1):
        piece_point(piece, piece[10] * n / samples, point)
        if not point_free(occupancy, clearance, offset, ps0, ps1, ps2, pad, ndim, point[0] / spacing[0],
                          point[1] / spacing[1], point[2] / spacing[2] if ndim == 3 else 0.0, clip_mm, radius_mm,
                          sure_free):
            return False
    return True


@numba.njit(cache=True)
def _segment_distance_mm(start, end, point, spacing, ndim):
    """Distance (mm) from ``point`` to the segment [start, end] (continuous indices)."""
    ab_sq = 0.0
    dot = 0.0
    for axis in range(ndim):
        ab = (end[axis] - start[axis]) * spacing[axis]
        ap = (point[axis] - start[axis]) * spacing[axis]
        ab_sq += ab * ab
        dot += ab * ap
    t = 0.0 if ab_sq == 0.0 else min(1.0, max(0.0, dot / ab_sq))
    distance_sq = 0.0
    for axis in range(ndim):
        d = (start[axis] + t * (end[axis] - start[axis]) - point[axis]) * spacing[axis]
        distance_sq += d * d
    return math.sqrt(distance_sq)


@numba.njit(cache=True)
def step_progress(start, end, target, spacing_m, ndim, voxel):
    """A step from ``start`` to ``end`` (continuous indices): (how near its chord passes the target (mm),
    its progress towards the target (voxels), the angle between its chord and the direction to the target)."""
    passed = _segment_distance_mm(start, end, target, spacing_m, ndim)
    to_goal_sq = 0.0
    chord_sq = 0.0
    dot_goal = 0.0
    remaining_sq = 0.0
    for axis in range(ndim):
        to_goal = (target[axis] - start[axis]) * spacing_m[axis]
        chord = (end[axis] - start[axis]) * spacing_m[axis]
        remaining = (target[axis] - end[axis]) * spacing_m[axis]
        to_goal_sq += to_goal * to_goal
        chord_sq += chord * chord
        dot_goal += chord * to_goal
        remaining_sq += remaining * remaining
    progress_voxels = (math.sqrt(to_goal_sq) - math.sqrt(remaining_sq)) / voxel
    alpha = 0.0
    if to_goal_sq > 0.0 and chord_sq > 0.0:
        alpha = math.acos(min(1.0, max(-1.0, dot_goal / math.sqrt(chord_sq * to_goal_sq))))
    return passed, progress_voxels, alpha


@numba.njit(cache=True)
def bend_reward(params, progress_voxels, alpha, fraction, clearance_mm, radius_mm, voxel):
    """The reward of a step that neither reached nor failed (module docstring); ``params`` as :func:`_step_all`'s."""
    k_progress, k2, k_bend, kobst, obstacle_voxels = params[1], params[2], params[3], params[4], params[5]
    reward = k_progress * progress_voxels - k2 * math.exp(alpha / math.pi) - k_bend * fraction * fraction
    if clearance_mm - radius_mm <= obstacle_voxels * voxel + 1e-4:
        reward -= kobst
    return reward


@numba.njit(cache=True)
def failure_reward(params, position, target, spacing_m, ndim, voxel):
    """The reward of a failed step: more than the per-step costs a straight way to the target would
    pay at their worst, so that ending an episode is never cheaper than going on."""
    kw, k2, k_bend, kobst = params[0], params[2], params[3], params[4]
    to_goal_sq = 0.0
    for axis in range(ndim):
        to_goal_sq += ((target[axis] - position[axis]) * spacing_m[axis]) ** 2
    return -kw - (k2 * math.e + k_bend + kobst) * math.sqrt(to_goal_sq) / voxel


@numba.njit(cache=True)
def observe_common(env, pad, occupancy, clearance, offset, padded_shape_m, spacing_m, ndim, kappa, device_params,
                   radius, position, heading, target, previous_action, action_count, patch_out, vector_out,
                   key_out):
    """The observation but its per-action features: the vector's direction to the target, distance,
    heading, offset in the cell, previous action and device, and the patch and its key."""
    device_features = int(device_params[DP_DEVICE_FEATURES])
    # Vector: direction to target, distance / 100 mm, heading, offset from the cell, previous action.
    to_target_mm = np.empty(3)
    for axis in range(ndim):
        to_target_mm[axis] = (target[env, axis] - position[env, axis]) * spacing_m[axis]
    write_direction(env, ndim, to_target_mm, vector_out)
    cell = np.empty(3, np.int64)
    for axis in range(3):
        cell[axis] = int(math.floor(position[env, axis] + 0.5)) if axis < ndim else 0
    for axis in range(ndim):
        vector_out[env, ndim + 1 + axis] = heading[env, axis]
        vector_out[env, 2 * ndim + 1 + axis] = position[env, axis] - cell[axis]
    for a in range(action_count):
        vector_out[env, 3 * ndim + 1 + a] = 0.0
    if previous_action[env] >= 0:
        vector_out[env, 3 * ndim + 1 + previous_action[env]] = 1.0
    if device_features:
        # The device: its full bend per step (radians) and its radius, both scaled to about [0, 1].
        turn = kappa[env] * device_params[DP_STEP_MM]
        vector_out[env, 3 * ndim + 1 + action_count] = turn / device_params[DP_TURN_SCALE]
        vector_out[env, 3 * ndim + 2 + action_count] = radius / device_params[DP_RADIUS_SCALE_MM]
    # The patch around the nearest cell (clamped into the padded map).
    ps = padded_shape_m
    goal_offset = np.empty(3, np.int64)
    for axis in range(ndim):
        cell[axis] = min(max(cell[axis], 0), ps[axis] - 2 * pad - 1)
    for axis in range(ndim):
        goal_offset[axis] = int(math.floor(target[env, axis] + 0.5)) - cell[axis]
    stride_i = ps[1] * ps[2]
    centre = offset + (cell[0] + pad) * stride_i + (cell[1] + pad) * ps[2] + (cell[2] + (pad if ndim == 3 else 0))
    copy_patch(env, centre, pad, ndim, stride_i, ps[2], occupancy, clearance, goal_offset, patch_out)
    # The patch is a function of its centre and the target's offset from it: one key for both.
    goal_flat = centre
    for axis in range(ndim):
        goal_flat += goal_offset[axis] * (stride_i if axis == 0 else (ps[2] if axis == 1 else 1))
    key_out[env] = centre * occupancy.shape[0] + goal_flat


@numba.njit(cache=True)
def _observe(env, pad, fractions, axes, arc_tables, occupancy, clearance, offsets, padded_shape, spacing,
             clip_mm, radius_mm, sure_free, ndim, lookahead_steps, kappa, device_params, map_id, position, heading,
             target, previous_action, patch_out, vector_out, mask_out, key_out):
    m = map_id[env]
    arc_table = arc_tables[env]
    offset = offsets[m]
    ps0, ps1, ps2 = padded_shape[m, 0], padded_shape[m, 1], padded_shape[m, 2]
    s0, s1, s2 = spacing[m, 0], spacing[m, 1], spacing[m, 2]
    x0, x1, x2 = position[env, 0], position[env, 1], position[env, 2]
    h0, h1, h2 = heading[env, 0], heading[env, 1], heading[env, 2]
    t0, t1, t2 = target[env, 0], target[env, 1], target[env, 2]
    radius = radius_mm[m]
    free_above = sure_free[m]
    end_sample = arc_table.shape[1] - 1
    action_count = fractions.shape[0]
    any_admissible = False
    device_features = int(device_params[DP_DEVICE_FEATURES])
    base_index = 3 * ndim + 1 + action_count + device_features
    for a in range(action_count):
        ok, y0, y1, y2, g0, g1, g2 = _arc_admissible(a, fractions, axes, arc_table, np.int64(0), ndim, x0, x1, x2, h0, h1, h2,
                                                     s0, s1, s2, occupancy, clearance, offset, ps0, ps1, ps2, pad,
                                                     clip_mm, radius, free_above)
        mask_out[env, a] = ok
        any_admissible = any_admissible or ok
        # Aim: the cosine between the heading after this bend and the direction to the target from there.
        aim = -1.0
        if ok:
            d0, d1 = (t0 - y0) * s0, (t1 - y1) * s1
            to_goal_sq = d0 * d0 + d1 * d1
            dot = d0 * g0 + d1 * g1
            if ndim == 3:
                d2 = (t2 - y2) * s2
                to_goal_sq += d2 * d2
                dot += d2 * g2
            aim = dot / math.sqrt(to_goal_sq) if to_goal_sq > 0.0 else 1.0
        vector_out[env, base_index + action_count + a] = aim
        # Look-ahead: how far the tip gets holding this bend (the catheter's view along each arc; a
        # perception, checked at step ends only, where the mask checks every quarter step).
        free_steps = 0
        if ok:
            free_steps = 1
            while free_steps < lookahead_steps:
                ok, y0, y1, y2, g0, g1, g2 = _arc_admissible(a, fractions, axes, arc_table, end_sample, ndim, y0, y1,
                                                             y2, g0, g1, g2, s0, s1, s2, occupancy, clearance, offset,
                                                             ps0, ps1, ps2, pad, clip_mm, radius, free_above)
                if not ok:
                    break
                free_steps += 1
        vector_out[env, base_index + a] = free_steps / lookahead_steps
    if not any_admissible:
        mask_out[env, 0] = True     # a choice still has to be made; it ends the episode as a failure
    observe_common(env, pad, occupancy, clearance, offset, padded_shape[m], spacing[m], ndim, kappa, device_params,
                   radius, position, heading, target, previous_action, action_count, patch_out, vector_out,
                   key_out)


@numba.njit(cache=True, parallel=True)
def _observe_selected(envs, pad, fractions, axes, arc_tables, occupancy, clearance, offsets, padded_shape, spacing,
                      clip_mm, radius_mm, sure_free, ndim, lookahead_steps, kappa, device_params, map_id, position,
                      heading, target, previous_action, patch_out, vector_out, mask_out, key_out):
    for index in numba.prange(envs.shape[0]):
        _observe(envs[index], pad, fractions, axes, arc_tables, occupancy, clearance, offsets, padded_shape, spacing,
                 clip_mm, radius_mm, sure_free, ndim, lookahead_steps, kappa, device_params, map_id, position, heading,
                 target, previous_action, patch_out, vector_out, mask_out, key_out)


@numba.njit(cache=True)
def _initial_headings(envs, rng_state, position, target, spacing, map_id, ndim, cone_rad, heading):
    for env in envs:
        _initial_heading(env, rng_state, position[env], target[env], spacing[map_id[env]], ndim, cone_rad,
                         heading[env])


@numba.njit(cache=True)
def _initial_heading(env, rng_state, position, target, spacing, ndim, cone_rad, out):
    """A heading drawn uniformly within ``cone_rad`` of the direction to the target (mm frame)."""
    u = np.zeros(3)
    norm = 0.0
    for axis in range(ndim):
        u[axis] = (target[axis] - position[axis]) * spacing[axis]
        norm += u[axis] * u[axis]
    norm = math.sqrt(norm)
    if norm == 0.0:
        u[0] = 1.0
    else:
        u /= norm
    if ndim == 2:
        angle = (2.0 * next_random(rng_state, env) - 1.0) * cone_rad
        c, s = math.cos(angle), math.sin(angle)
        out[0] = c * u[0] - s * u[1]
        out[1] = s * u[0] + c * u[1]
        out[2] = 0.0
        return
    cos_theta = 1.0 - next_random(rng_state, env) * (1.0 - math.cos(cone_rad))
    sin_theta = math.sqrt(max(0.0, 1.0 - cos_theta * cos_theta))
    phi = 2.0 * math.pi * next_random(rng_state, env)
    # An orthonormal pair normal to u: e1 = u x (the axis least aligned with u), e2 = u x e1. Written
    # out, as numpy's cross and argmin cost seconds of compilation in every kernel that inlines them.
    ax, ay, az = abs(u[0]), abs(u[1]), abs(u[2])
    hx, hy, hz = (1.0, 0.0, 0.0) if ax <= ay and ax <= az else ((0.0, 1.0, 0.0) if ay <= az else (0.0, 0.0, 1.0))
    e1x, e1y, e1z = u[1] * hz - u[2] * hy, u[2] * hx - u[0] * hz, u[0] * hy - u[1] * hx
    norm = math.sqrt(e1x * e1x + e1y * e1y + e1z * e1z)
    e1x, e1y, e1z = e1x / norm, e1y / norm, e1z / norm
    e2x, e2y, e2z = u[1] * e1z - u[2] * e1y, u[2] * e1x - u[0] * e1z, u[0] * e1y - u[1] * e1x
    c, s = math.cos(phi), math.sin(phi)
    out[0] = cos_theta * u[0] + sin_theta * (c * e1x + s * e2x)
    out[1] = cos_theta * u[1] + sin_theta * (c * e1y + s * e2y)
    out[2] = cos_theta * u[2] + sin_theta * (c * e1z + s * e2z)


@numba.njit(cache=True)
def _reset_env(env, rng_state, map_count, start_cells, start_ranges, target_cells, target_ranges, offsets,
               padded_shape, spacing, pad, ndim, cone_rad, goal_radius_mm, map_id, position, heading, target,
               previous_action, steps, episode_return, fractions, arc_tables, kappa, device_params, occupancy,
               clearance, clip_mm, radius_mm, sure_free):
    m = int(next_random(rng_state, env) * map_count)
    kappa_low, kappa_high = device_params[DP_KAPPA_LOW], device_params[DP_KAPPA_HIGH]
    if kappa_high > kappa_low:
        # Log-uniform: a policy for limits from 0.005 to 0.05 mm^-1 sees every decade alike.
        u = next_random(rng_state, env)
        kappa[env] = math.exp(math.log(kappa_low) + u * (math.log(kappa_high) - math.log(kappa_low)))
        _fill_arc_table(arc_tables[env], fractions, kappa[env], device_params[DP_STEP_MM])
    ps = padded_shape[m]
    lead = np.zeros(3, np.int64)
    for axis in range(ndim):
        lead[axis] = pad
    cell = np.empty(3, np.int64)
    # With hard starts, an episode whose one arc from the start already reaches the target is drawn
    # again (up to that many times): the planner tries that arc before its policy's first step, so
    # such an episode teaches the policy nothing it will use.
    draws = max(1, int(device_params[DP_RESET_DRAWS]))
    for _ in range(draws):
        begin, end = target_ranges[m, 0], target_ranges[m, 1]
        unflatten_padded(target_cells[begin + int(next_random(rng_state, env) * (end - begin))], offsets[m], ps, cell)
        for axis in range(3):
            target[env, axis] = float(cell[axis] - lead[axis])
        begin, end = start_ranges[m, 0], start_ranges[m, 1]
        # A start already within the goal radius would end the episode before it begins: draw again.
        for _ in range(64):
            unflatten_padded(start_cells[begin + int(next_random(rng_state, env) * (end - begin))], offsets[m], ps,
                             cell)
            distance_sq = 0.0
            for axis in range(3):
                position[env, axis] = float(cell[axis] - lead[axis])
                if axis < ndim:
                    distance_sq += ((position[env, axis] - target[env, axis]) * spacing[m, axis]) ** 2
            if math.sqrt(distance_sq) > goal_radius_mm:
                break
        _initial_heading(env, rng_state, position[env], target[env], spacing[m], ndim, cone_rad, heading[env])
        if draws == 1 or not _connects(ndim, position[env, 0], position[env, 1], position[env, 2], heading[env, 0],
                                       heading[env, 1], heading[env, 2], target[env], spacing[m, 0], spacing[m, 1],
                                       spacing[m, 2], kappa[env], occupancy, clearance, offsets[m], ps[0], ps[1],
                                       ps[2], pad, clip_mm, radius_mm[m], sure_free[m]):
            break
    map_id[env] = m
    previous_action[env] = -1
    steps[env] = 0
    episode_return[env] = 0.0


@numba.njit(cache=True, parallel=True)
def _step_all(actions, pad, fractions, axes, arc_tables, occupancy, clearance, offsets, padded_shape, spacing,
              radius_mm, sure_free, ndim, kappa, device_params, start_cells, start_ranges, target_cells, target_ranges,
              rng_state, map_id, position,
              heading, target, previous_action, steps, episode_return, finished, max_steps, params, auto_reset, reward_out,
              terminated_out, truncated_out, final_return, final_length, final_success, patch_out, vector_out,
              mask_out, key_out):
    """params: kw, k_progress, k2, k_bend, kobst, obstacle voxels, goal radius mm, clip mm, cone rad,
    look-ahead steps (the arcs' curvature and length are in each environment's ``arc_tables`` row;
    ``device_params``: the device and reset slots named ``DP_*`` above; its last, ``DP_RESET_DRAWS``, is
    how many times a reset may draw an episode (hard starts; 1 without))."""
    kw, goal_radius_mm, clip_mm = params[0], params[6], params[7]
    cone_rad, lookahead_steps = params[8], int(params[9])
    connect_goal = params[10] > 0.0
    for env in numba.prange(actions.shape[0]):
        if finished[env]:
            record_idle(env, reward_out, terminated_out, truncated_out, final_length)
            continue
        m = map_id[env]
        ps0, ps1, ps2 = padded_shape[m, 0], padded_shape[m, 1], padded_shape[m, 2]
        voxel = 0.0
        for axis in range(ndim):
            voxel += spacing[m, axis]
        voxel /= ndim
        a = actions[env]
        new_position, new_heading = np.empty(3), np.empty(3)
        admissible, new_position[0], new_position[1], new_position[2], new_heading[0], new_heading[1], \
            new_heading[2] = _arc_admissible(a, fractions, axes, arc_tables[env], np.int64(0), ndim, position[env, 0],
                                             position[env, 1], position[env, 2], heading[env, 0], heading[env, 1],
                                             heading[env, 2], spacing[m, 0], spacing[m, 1], spacing[m, 2], occupancy,
                                             clearance, offsets[m], ps0, ps1, ps2, pad, clip_mm, radius_mm[m],
                                             sure_free[m])
        terminated = False
        failed = False
        if admissible:
            passed, progress_voxels, alpha = step_progress(position[env], new_position, target[env], spacing[m], ndim,
                                                           voxel)
            connected = False
            if connect_goal:
                connected = _connects(ndim, new_position[0], new_position[1], new_position[2], new_heading[0],
                                      new_heading[1], new_heading[2], target[env], spacing[m, 0], spacing[m, 1],
                                      spacing[m, 2], kappa[env], occupancy, clearance, offsets[m], ps0, ps1, ps2,
                                      pad, clip_mm, radius_mm[m], sure_free[m])
            if passed <= goal_radius_mm or connected:
                reward = kw
                terminated = True
            else:
                clearance_mm = clearance_at_index(clearance, offsets[m], ps0, ps1, ps2, pad, ndim, new_position[0],
                                                  new_position[1], new_position[2], clip_mm)
                reward = bend_reward(params, progress_voxels, alpha, fractions[a], clearance_mm, radius_mm[m], voxel)
            for axis in range(3):
                position[env, axis] = new_position[axis]
                heading[env, axis] = new_heading[axis]
            previous_action[env] = a
        else:
            failed = True
            reward = failure_reward(params, position[env], target[env], spacing[m], ndim, voxel)
        if record_step(env, reward, terminated, failed, max_steps, steps, episode_return, reward_out, terminated_out,
                        truncated_out, final_return, final_length, final_success):
            if auto_reset:
                _reset_env(env, rng_state, offsets.shape[0], start_cells, start_ranges, target_cells, target_ranges,
                           offsets, padded_shape, spacing, pad, ndim, cone_rad, goal_radius_mm, map_id, position,
                           heading, target, previous_action, steps, episode_return, fractions, arc_tables, kappa,
                           device_params, occupancy, clearance, clip_mm, radius_mm, sure_free)
            else:
                finished[env] = True
        _observe(env, pad, fractions, axes, arc_tables, occupancy, clearance, offsets, padded_shape, spacing,
                 clip_mm, radius_mm, sure_free, ndim, lookahead_steps, kappa, device_params, map_id, position, heading,
                 target, previous_action, patch_out, vector_out, mask_out, key_out)


@numba.njit(cache=True, parallel=True)
def _reset_selected(selected, pad, fractions, axes, arc_tables, occupancy, clearance, offsets, padded_shape,
                    spacing, clip_mm, radius_mm, sure_free, ndim, lookahead_steps, kappa, device_params, cone_rad,
                    goal_radius_mm, start_cells, start_ranges, target_cells, target_ranges, rng_state, map_id, position,
                    heading, target, previous_action, steps, episode_return, finished, patch_out, vector_out, mask_out,
                    key_out):
    for env in numba.prange(selected.shape[0]):
        if selected[env]:
            _reset_env(env, rng_state, offsets.shape[0], start_cells, start_ranges, target_cells, target_ranges,
                       offsets, padded_shape, spacing, pad, ndim, cone_rad, goal_radius_mm, map_id, position, heading,
                       target, previous_action, steps, episode_return, fractions, arc_tables, kappa, device_params,
                       occupancy, clearance, clip_mm, radius_mm, sure_free)
            finished[env] = False
            _observe(env, pad, fractions, axes, arc_tables, occupancy, clearance, offsets, padded_shape,
                     spacing, clip_mm, radius_mm, sure_free, ndim, lookahead_steps, kappa, device_params, map_id,
                     position, heading, target, previous_action, patch_out, vector_out, mask_out, key_out)


def bend_directions(ndim: int, axes: np.ndarray, headings: np.ndarray) -> np.ndarray:
    """(N, 3) unit bending directions of actions with bend ``axes`` (N, 3) from ``headings`` (N, 3),
    as the kernels bend (zero for going straight): the vectorised ``_bend_direction``."""
    axes = np.asarray(axes, float)
    headings = np.asarray(headings, float)
    if ndim == 2:
        bends = np.stack([-axes[:, 0] * headings[:, 1], axes[:, 0] * headings[:, 0], np.zeros(len(axes))], axis=1)
    else:
        bends = axes - np.einsum("na,na->n", axes, headings)[:, None] * headings
    norms = np.linalg.norm(bends, axis=1, keepdims=True)
    return np.where(norms > 0, bends / np.where(norms > 0, norms, 1.0), 0.0)


STATE_SPECS = {"map_id": ((), "int64"), "position": ((3,), "float64"), "heading": ((3,), "float64"),
               "target": ((3,), "float64"), "previous_action": ((), "int64"), "steps": ((), "int64"),
               "episode_return": ((), "float64"), "finished": ((), "bool"), "rng_state": ((), "uint64"),
               "kappa": ((), "float64")}


class SteeringCatheterEnv(BatchedEnvironmentBase):
    """N bounded-curvature steering environments stepping together (see the module docstring).

    The same interface as :class:`~CatheterRLPlannerLib.rl.grid_env.BatchedCatheterEnv`: ``patch``,
    ``vector``, ``action_mask``, ``reset``, ``step``, ``state_dict`` / ``load_state_dict``.
    """

    STATE_SPECS = STATE_SPECS

    def __init__(self, grids: Sequence[OccupancyGrid], n_envs: int, config: EnvConfig | None = None,
                 seed: int | Sequence[int] = 0, auto_reset: bool = True, regions: bool = True):
        config = (config or EnvConfig(ndim=grids[0].ndim if grids else 2, action_space="steer")).resolved()
        if config.action_space != "steer":
            raise PlannerInputError("SteeringCatheterEnv needs an EnvConfig with action_space='steer'")
        if config.observation != "egocentric":
            raise PlannerInputError("the steering action space uses the egocentric observation; "
                                    f"got observation={config.observation!r}")
        self._attach_maps(grids, n_envs, config, auto_reset, regions)
        self.ndim = config.ndim
        self.fractions, self.axes = steering_actions(config.ndim, config.bend_levels)
        self.action_count = len(self.fractions)
        voxel_mm = float(self.maps.spacing[:, :config.ndim].mean())
        self.step_mm = config.step_voxels * voxel_mm
        self.goal_radius_mm = max(config.goal_tolerance_mm, voxel_mm)
        self.max_steps = self._step_limit(1.5 / config.step_voxels)
        side = 2 * config.patch_radius + 1
        self.patch_shape = (3,) + (side,) * config.ndim
        self._allocate(self.patch_shape, config.vector_size)
        self._patch_key = np.zeros(self.n_envs, np.int64)
        low, high = config.kappa_range_per_mm or (config.kappa_max_per_mm, config.kappa_max_per_mm)
        self.device_params = np.empty(DP_RESET_DRAWS + 1, np.float64)
        self.device_params[[DP_KAPPA_LOW, DP_KAPPA_HIGH, DP_STEP_MM]] = low, high, self.step_mm
        self.device_params[DP_DEVICE_FEATURES] = 2 if config.observe_device else 0
        self.device_params[[DP_TURN_SCALE, DP_RADIUS_SCALE_MM]] = DEVICE_TURN_SCALE, DEVICE_RADIUS_SCALE_MM
        self.device_params[DP_RESET_DRAWS] = self._arc_reset_draws(config)
        self.arc_tables = np.empty((self.n_envs, self.action_count, _ARC_SAMPLES, 4))
        self.set_kappa(config.kappa_max_per_mm)
        self.cone_rad = math.radians(config.heading_cone_deg)
        self.params = np.array([config.kw, config.k_progress, config.k2, config.k_bend, config.kobst,
                                config.obstacle_distance_voxels, self.goal_radius_mm, config.clearance_clip_mm,
                                self.cone_rad, config.lookahead_steps, 1.0 if config.connect_goal else 0.0],
                               np.float64)
        self.reset(seed)

    def _arc_reset_draws(self, config: EnvConfig) -> int:
        """How many times a reset may draw an episode whose start already connects by one arc."""
        return HARD_START_DRAWS if config.hard_starts else 1

    def _kinematics(self):
        maps = self.maps
        return (maps.pad, self.fractions, self.axes, self.arc_tables, maps.occupancy,
                maps.clearance, maps.offsets, maps.padded_shape, maps.spacing, self.config.clearance_clip_mm,
                maps.catheter_radius_mm, maps.clearance_sure_free, self.ndim, self.config.lookahead_steps, self.kappa,
                self.device_params)

    def set_kappa(self, kappa_max_per_mm, envs=None) -> None:
        """Set the curvature limit (mm^-1) the given environments (default all) bend at, until their
        next reset draws one (when the config has a ``kappa_range_per_mm``). Observe afterwards."""
        envs = np.arange(self.n_envs) if envs is None else np.asarray(envs, np.int64)
        values = np.broadcast_to(np.asarray(kappa_max_per_mm, float), envs.shape)
        if not np.all(values > 0):
            raise PlannerInputError(f"the steering environment's curvature limit must be positive, got {kappa_max_per_mm}")
        for env, value in zip(envs.tolist(), values.tolist()):
            self.kappa[env] = value
            _fill_arc_table(self.arc_tables[env], self.fractions, value, self.step_mm)

    def load_state_dict(self, state: dict[str, np.ndarray]) -> dict:
        if "kappa" not in state:           # a checkpoint from before per-episode curvature limits
            state = {**state, "kappa": np.full(self.n_envs, self.config.kappa_max_per_mm)}
        return super().load_state_dict(state)

    def _restore_derived(self) -> None:
        """Each environment's arcs follow from its loaded curvature limit."""
        self.set_kappa(self.kappa.copy())

    def _observe_all(self) -> None:
        self._observe_envs(np.arange(self.n_envs))

    def _observe_envs(self, envs: np.ndarray) -> None:
        """Observe several environments in one parallel call (a planner places 64 at a time)."""
        _observe_selected(np.asarray(envs, np.int64), *self._kinematics(), self.map_id, self.position, self.heading,
                          self.target, self.previous_action, self.patch_rows, self.vector, self.action_mask,
                          self._patch_key)

    def reset(self, seed: int | Sequence[int] | None = None, env_mask: np.ndarray | None = None) -> dict:
        selected = self._selected(seed, env_mask)
        maps = self.maps
        _reset_selected(selected, *self._kinematics(), self.cone_rad, self.goal_radius_mm, maps.start_cells,
                        maps.start_ranges, maps.target_cells, maps.target_ranges, self.rng_state, self.map_id,
                        self.position, self.heading, self.target, self.previous_action, self.steps,
                        self.episode_return, self.finished, self.patch_rows, self.vector, self.action_mask,
                        self._patch_key)
        return self.observation()

    def step(self, actions: np.ndarray) -> tuple[dict, np.ndarray, np.ndarray, np.ndarray, dict]:
        _step_all(self._checked_actions(actions), *self._step_maps(), *self._step_episodes(), *self._step_outputs())
        return self._step_result()

    def _step_maps(self) -> tuple:
        """The step kernels' maps and device arguments, in their order."""
        maps = self.maps
        return (maps.pad, self.fractions, self.axes, self.arc_tables, maps.occupancy, maps.clearance, maps.offsets,
                maps.padded_shape, maps.spacing, maps.catheter_radius_mm, maps.clearance_sure_free, self.ndim,
                self.kappa, self.device_params)

    def _step_episodes(self) -> tuple:
        """The step kernels' reset regions and per-environment episode state, in their order."""
        maps = self.maps
        return (maps.start_cells, maps.start_ranges, maps.target_cells, maps.target_ranges, self.rng_state,
                self.map_id, self.position, self.heading, self.target, self.previous_action, self.steps,
                self.episode_return, self.finished, self.max_steps, self.params, self.auto_reset)

    def _step_outputs(self) -> tuple:
        """The step kernels' outputs: the step's results, then the observation."""
        return (self.reward, self.terminated, self.truncated, self.final_return, self.final_length,
                self.final_success, self.patch_rows, self.vector, self.action_mask, self._patch_key)

    def patch_keys(self) -> np.ndarray:
        """(N,) int64: environments with equal keys observe equal patches."""
        return self._patch_key

    def draw_headings(self, envs: Sequence[int], seed: int) -> None:
        """New headings within ``heading_cone_deg`` of the direction to the target, as episodes
        start with, for the given environments (each from its own stream, seeded from ``seed``)."""
        envs = np.asarray([int(env) for env in envs], np.int64)
        for env in envs.tolist():
            self.rng_state[env] = seed_state(int(seed) * 7919 + env)
        _initial_headings(envs, self.rng_state, self.position, self.target, self.maps.spacing, self.map_id, self.ndim,
                          self.cone_rad, self.heading)
        self._observe_envs(envs)

    def set_state(self, env: int, map_index: int, position_ijk, target_ijk, heading=None,
                  previous_action: int = -1) -> None:
        """Place a tip (continuous grid indices), its target and heading (physical unit vector;
        default: straight at the target)."""
        self.set_states([env], map_index, [position_ijk], [target_ijk], None if heading is None else [heading],
                        previous_action)

    def set_states(self, envs: Sequence[int], map_index: int, positions_ijk, targets_ijk, headings=None,
                   previous_action: int = -1) -> None:
        """:meth:`set_state` of several environments (``headings`` one per environment, default
        straight at each target), observed in one parallel call."""
        envs = np.asarray([int(env) for env in envs], np.int64)
        ndim = self.ndim

        def rows(values):
            out = np.zeros((len(envs), 3))
            out[:, :ndim] = np.asarray(values, float).reshape(len(envs), -1)[:, :ndim]
            return out

        positions, targets = rows(positions_ijk), rows(targets_ijk)
        directions = (targets - positions) * self.maps.spacing[map_index] if headings is None else rows(headings)
        norms = np.linalg.norm(directions, axis=1)
        if not np.all(norms > 0):
            raise PlannerInputError("the initial heading must be a non-zero vector (the tip is on the target?)")
        self.map_id[envs] = map_index
        self.position[envs] = positions
        self.target[envs] = targets
        self.heading[envs] = directions / norms[:, None]
        self.previous_action[envs] = previous_action
        self.steps[envs] = 0
        self.episode_return[envs] = 0.0
        self.finished[envs] = False
        self._observe_envs(envs)
