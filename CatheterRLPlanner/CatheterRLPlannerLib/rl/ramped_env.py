"""The steering MDP for a device whose curvature changes at a bounded rate: the curvature is state.

:mod:`.steer_env` bends at once: each action is an arc, so the curvature jumps at every step. A
programmable bevel-tip needle changes its curvature at a finite rate while it advances, so here
the tip carries its curvature vector (k1, k2) in a rotation-minimising frame, and an action is an
**aim**: the same 13 (3D) or 5 (2D) bends as :mod:`.steer_env` (straight, or a fraction of κ_max
towards a grid axis projected normal to the heading). Over a step the curvature moves towards the
aim at the episode's rate sigma (1/mm^2), and holds there once it arrives
(:func:`..space.ramps.primitive_knots`, the lattice's ramped primitive), integrated in 0.5 mm cells
(:mod:`..space.ramps`). A policy therefore has to start a bend before the obstacle it avoids, and
every path it steers keeps |dk/ds| <= sigma and |k| <= κ_max by construction.

Each episode starts straight (k = 0, the catheter leaving its guide) and draws its rate
log-uniformly from ``curvature_rate_range_per_mm2`` (a planner sets the device's). With
``connect_goal`` an episode succeeds once the ramped connection from the tip to the target
(:func:`..space.ramps.connect_profile`: from the tip's curvature to the arc that ends on the
target) is within κ_max and keeps the clearance; the planner's goal connection.

Observation: :mod:`.steer_env`'s, with the look-ahead of each action read along its ramped
primitives (holding the aim) and its aim read where that look-ahead ends (a ramp turns the tip
little in one step), and two more features at the end of the vector: the curvature vector in the
grid's frame over κ_max (ndim values), and how much of κ_max the rate reaches in one step. The
configs look twice as far ahead as steer_env's (24 steps, 48 mm on the 2 mm training maps): at
0.0014 mm^-2 the curvature takes 10 mm to reach 0.014 mm^-1, and a tip holding a bend has left the
straight line by only 0.4 mm after 12 mm.
"""

from __future__ import annotations

import math
from typing import Sequence

import numba
import numpy as np

from ..anatomy.grid import OccupancyGrid
from ..errors import PlannerInputError
from ..space.curves import PIECE_WIDTH, piece_point
from ..space.ramps import CONNECTION_KNOTS, PRIMITIVE_KNOTS, PROFILE_WIDTH, RAMP_SUB_MM, connect_profile, entry_state, integrate_knots, \
    primitive_knots
from ..space.validity import clearance_at_index, point_free
from .env_base import EnvConfig, next_random, record_idle, record_step
from .steer_env import (DP_DEVICE_FEATURES, STATE_SPECS as STEER_STATE_SPECS, SteeringCatheterEnv, _bend_direction,
                        _reset_env, bend_reward, failure_reward, observe_common, step_progress)

# The slots of ``ramp_params``: the rate range drawn at reset (1/mm^2), the cell of the integration
# (mm), the depth an episode starts at (mm), and how many times a reset may draw an episode.
RP_RATE_LOW, RP_RATE_HIGH, RP_SUB_MM, RP_START_DEPTH_MM, RP_RESET_DRAWS = range(5)
_STEP_SAMPLES = 4           # clearance samples per step and piece, as steer_env's quarter steps
# A connection integrated into more pieces than this (a ramp of over 500 mm) is not tried.
CONNECTION_PIECES = 1024


# --------------------------------------------------------------------------------------------
# Compiled kernels: the tip's frame (p, t, u, v) is in the map's mm frame (continuous index x spacing)
@numba.njit(cache=True)
def _pieces_free(pieces, count, sample_mm, ends_only, ndim, spacing_m, occupancy, clearance, offset, ps, pad, clip_mm,
                 radius, sure_free):
    """Whether ``pieces[:count]`` keep the clearance at samples at most ``sample_mm`` apart (or, with
    ``ends_only``, at the last piece's end: the look-ahead's perception)."""
    point = np.empty(3)
    first = count - 1 if ends_only else 0
    for i in range(first, count):
        length = pieces[i, 10]
        samples = 1 if ends_only else max(1, int(math.ceil(length / sample_mm - 1e-9)))
        for n in range(1, samples + 1):
            piece_point(pieces[i], length * n / samples, point)
            if not point_free(occupancy, clearance, offset, ps[0], ps[1], ps[2], pad, ndim, point[0] / spacing_m[0],
                              point[1] / spacing_m[1], point[2] / spacing_m[2] if ndim == 3 else 0.0, clip_mm,
                              radius, sure_free):
                return False
    return True


@numba.njit(cache=True)
def aim_of(a, fractions, axes, ndim, frame, kappa):
    """(ok, the Bishop curvature (a1, a2) of action ``a`` from the tip's ``frame``); not ok when its
    axis is too close to the heading (as :mod:`.steer_env` masks it)."""
    if fractions[a] <= 0.0:
        return True, 0.0, 0.0
    ok, b0, b1, b2 = _bend_direction(ndim, axes[a, 0], axes[a, 1], axes[a, 2], frame[3], frame[4], frame[5])
    if not ok:
        return False, 0.0, 0.0
    magnitude = fractions[a] * kappa
    a1 = magnitude * (b0 * frame[6] + b1 * frame[7] + b2 * frame[8])
    a2 = 0.0 if ndim == 2 else magnitude * (b0 * frame[9] + b1 * frame[10] + b2 * frame[11])
    return True, a1, a2


@numba.njit(cache=True)
def primitive_step(frame, k1, k2, depth, a1, a2, rate, step_mm, sub_mm, knots, pieces):
    """One step of ``step_mm`` from ``frame`` (advanced in place) with curvature (k1, k2) at ``depth``
    towards aim (a1, a2): its knots into ``knots`` and its pieces into ``pieces``; returns the count."""
    primitive_knots(depth, k1, k2, a1, a2, rate, step_mm, knots)
    return integrate_knots(frame, knots, PRIMITIVE_KNOTS, depth, sub_mm, pieces)


@numba.njit(cache=True)
def ramped_connects(frame, k1, k2, depth, goal_mm, rate, kappa, ndim, sub_mm, sample_mm, spacing_m, occupancy,
                    clearance, offset, ps, pad, clip_mm, radius, sure_free, knots, pieces):
    """Whether the ramped connection from the tip to ``goal_mm`` is within κ_max and keeps the clearance."""
    count = connect_profile(frame, depth, k1, k2, goal_mm, rate, kappa, ndim == 2, sub_mm, knots)
    if count <= 0:
        return False
    walk = frame.copy()
    written = integrate_knots(walk, knots, count, depth, sub_mm, pieces)
    return written > 0 and _pieces_free(pieces, written, sample_mm, False, ndim, spacing_m, occupancy, clearance, offset,
                                        ps, pad, clip_mm, radius, sure_free)


@numba.njit(cache=True)
def _observe_ramped(env, pad, fractions, axes, occupancy, clearance, offsets, padded_shape, spacing, clip_mm, radius_mm,
                    sure_free, ndim, lookahead_steps, kappa, device_params, ramp_params, step_mm, map_id, position,
                    heading, target, previous_action, frame, curvature, depth, rate, patch_out, vector_out, mask_out,
                    key_out):
    m = map_id[env]
    offset = offsets[m]
    ps = padded_shape[m]
    spacing_m = spacing[m]
    radius = radius_mm[m]
    sub_mm = ramp_params[RP_SUB_MM]
    sample_mm = step_mm / _STEP_SAMPLES
    action_count = fractions.shape[0]
    base_index = 3 * ndim + 1 + action_count + int(device_params[DP_DEVICE_FEATURES])
    knots = np.empty((PRIMITIVE_KNOTS, PROFILE_WIDTH))
    pieces = np.empty((int(math.ceil(step_mm / sub_mm)) + 3, PIECE_WIDTH))
    walk = np.empty(12)
    ahead = np.empty(12)
    target_mm = np.zeros(3)
    for axis in range(ndim):
        target_mm[axis] = target[env, axis] * spacing_m[axis]
    any_admissible = False
    for a in range(action_count):
        ok, a1, a2 = aim_of(a, fractions, axes, ndim, frame[env], kappa[env])
        aim = -1.0
        free_steps = 0
        if ok:
            walk[:] = frame[env]
            written = primitive_step(walk, curvature[env, 0], curvature[env, 1], depth[env], a1, a2, rate[env], step_mm,
                                     sub_mm, knots, pieces)
            ok = written > 0 and _pieces_free(pieces, written, sample_mm, False, ndim, spacing_m, occupancy, clearance,
                                              offset, ps, pad, clip_mm, radius, sure_free[m])
        mask_out[env, a] = ok
        any_admissible = any_admissible or ok
        if ok:
            # Look-ahead: how far the tip gets holding this aim, checked at step ends.
            free_steps = 1
            c1, c2, g = knots[2, 1], knots[2, 2], depth[env] + step_mm
            while free_steps < lookahead_steps:
                ahead[:] = walk
                written = primitive_step(ahead, c1, c2, g, a1, a2, rate[env], step_mm, sub_mm, knots, pieces)
                if written <= 0 or not _pieces_free(pieces, written, sample_mm, True, ndim, spacing_m, occupancy,
                                                    clearance, offset, ps, pad, clip_mm, radius, sure_free[m]):
                    break
                walk[:] = ahead
                c1, c2, g = knots[2, 1], knots[2, 2], g + step_mm
                free_steps += 1
            # Aim: the cosine between the heading where the look-ahead ends and the direction to the
            # target from there. A ramp turns the tip little in one step; where holding the aim leads
            # is what tells the bends apart.
            to_goal_sq, dot = 0.0, 0.0
            for axis in range(ndim):
                d = target_mm[axis] - walk[axis]
                to_goal_sq += d * d
                dot += d * walk[3 + axis]
            aim = dot / math.sqrt(to_goal_sq) if to_goal_sq > 0.0 else 1.0
        vector_out[env, base_index + a] = free_steps / lookahead_steps
        vector_out[env, base_index + action_count + a] = aim
    if not any_admissible:
        mask_out[env, 0] = True     # a choice still has to be made; it ends the episode as a failure
    observe_common(env, pad, occupancy, clearance, offset, ps, spacing_m, ndim, kappa, device_params, radius, position,
                   heading, target, previous_action, action_count, patch_out, vector_out, key_out)
    # The curvature in the grid's frame (over κ_max), and the share of κ_max one step's ramp reaches.
    ramp_index = base_index + 2 * action_count
    for axis in range(ndim):
        world = curvature[env, 0] * frame[env, 6 + axis] + curvature[env, 1] * frame[env, 9 + axis]
        vector_out[env, ramp_index + axis] = world / kappa[env]
    vector_out[env, ramp_index + ndim] = min(1.0, rate[env] * step_mm / kappa[env])


@numba.njit(cache=True, parallel=True)
def _observe_ramped_selected(envs, pad, fractions, axes, occupancy, clearance, offsets, padded_shape, spacing, clip_mm,
                             radius_mm, sure_free, ndim, lookahead_steps, kappa, device_params, ramp_params, step_mm,
                             map_id, position, heading, target, previous_action, frame, curvature, depth, rate,
                             patch_out, vector_out, mask_out, key_out):
    for index in numba.prange(envs.shape[0]):
        _observe_ramped(envs[index], pad, fractions, axes, occupancy, clearance, offsets, padded_shape, spacing, clip_mm,
                        radius_mm, sure_free, ndim, lookahead_steps, kappa, device_params, ramp_params, step_mm, map_id,
                        position, heading, target, previous_action, frame, curvature, depth, rate, patch_out,
                        vector_out, mask_out, key_out)


@numba.njit(cache=True)
def start_frame(env, ndim, spacing_m, position, heading, start_depth, frame, curvature, depth):
    """A tip that starts straight: its frame from its position and heading, no curvature."""
    p = np.zeros(3)
    for axis in range(ndim):
        p[axis] = position[env, axis] * spacing_m[axis]
    entry_state(p, heading[env], ndim == 2, frame[env])
    curvature[env, 0], curvature[env, 1] = 0.0, 0.0
    depth[env] = start_depth


@numba.njit(cache=True)
def _reset_ramped(env, rng_state, start_cells, start_ranges, target_cells, target_ranges, offsets, padded_shape,
                  spacing, pad, ndim, cone_rad, goal_radius_mm, map_id, position, heading, target, previous_action,
                  steps, episode_return, fractions, arc_tables, kappa, device_params, ramp_params, step_mm, occupancy,
                  clearance, clip_mm, radius_mm, sure_free, frame, curvature, depth, rate):
    low, high = ramp_params[RP_RATE_LOW], ramp_params[RP_RATE_HIGH]
    draws = max(1, int(ramp_params[RP_RESET_DRAWS]))
    knots = np.empty((CONNECTION_KNOTS, PROFILE_WIDTH))
    pieces = np.empty((CONNECTION_PIECES, PIECE_WIDTH))
    goal = np.zeros(3)
    for _ in range(draws):
        # steer_env's draw (map, κ_max, target, start, heading), once per try (its own redraws are off).
        _reset_env(env, rng_state, offsets.shape[0], start_cells, start_ranges, target_cells, target_ranges, offsets,
                   padded_shape, spacing, pad, ndim, cone_rad, goal_radius_mm, map_id, position, heading, target,
                   previous_action, steps, episode_return, fractions, arc_tables, kappa, device_params, occupancy,
                   clearance, clip_mm, radius_mm, sure_free)
        # Log-uniform, as the curvature limit: every decade of rates alike.
        rate[env] = low if high <= low else math.exp(math.log(low) + next_random(rng_state, env)
                                                     * (math.log(high) - math.log(low)))
        m = map_id[env]
        start_frame(env, ndim, spacing[m], position, heading, ramp_params[RP_START_DEPTH_MM], frame, curvature, depth)
        if draws == 1:
            break
        for axis in range(ndim):
            goal[axis] = target[env, axis] * spacing[m, axis]
        # With hard starts, an episode whose start already connects is drawn again (as steer_env's).
        if not ramped_connects(frame[env], 0.0, 0.0, depth[env], goal, rate[env], kappa[env], ndim,
                               ramp_params[RP_SUB_MM], step_mm / _STEP_SAMPLES, spacing[m], occupancy, clearance,
                               offsets[m], padded_shape[m], pad, clip_mm, radius_mm[m], sure_free[m], knots, pieces):
            break


@numba.njit(cache=True, parallel=True)
def _step_ramped(actions, pad, fractions, axes, arc_tables, occupancy, clearance, offsets, padded_shape, spacing,
                 radius_mm, sure_free, ndim, kappa, device_params, ramp_params, step_mm, start_cells, start_ranges,
                 target_cells, target_ranges, rng_state, map_id, position, heading, target, previous_action, steps,
                 episode_return, finished, max_steps, params, auto_reset, frame, curvature, depth, rate, reward_out,
                 terminated_out, truncated_out, final_return, final_length, final_success, patch_out, vector_out,
                 mask_out, key_out):
    """:func:`.steer_env._step_all` with ramped steps (``params`` the same slots)."""
    kw, goal_radius_mm, clip_mm = params[0], params[6], params[7]
    cone_rad, lookahead_steps = params[8], int(params[9])
    connect_goal = params[10] > 0.0
    sub_mm = ramp_params[RP_SUB_MM]
    for env in numba.prange(actions.shape[0]):
        if finished[env]:
            record_idle(env, reward_out, terminated_out, truncated_out, final_length)
            continue
        m = map_id[env]
        spacing_m = spacing[m]
        voxel = 0.0
        for axis in range(ndim):
            voxel += spacing_m[axis]
        voxel /= ndim
        a = actions[env]
        knots = np.empty((CONNECTION_KNOTS, PROFILE_WIDTH))
        pieces = np.empty((CONNECTION_PIECES, PIECE_WIDTH))
        walk = frame[env].copy()
        admissible, a1, a2 = aim_of(a, fractions, axes, ndim, walk, kappa[env])
        if admissible:
            written = primitive_step(walk, curvature[env, 0], curvature[env, 1], depth[env], a1, a2, rate[env],
                                     step_mm, sub_mm, knots, pieces)
            admissible = written > 0 and _pieces_free(pieces, written, step_mm / _STEP_SAMPLES, False, ndim, spacing_m,
                                                      occupancy, clearance, offsets[m], padded_shape[m], pad, clip_mm,
                                                      radius_mm[m], sure_free[m])
        terminated = False
        failed = False
        if admissible:
            new_position = np.zeros(3)
            for axis in range(ndim):
                new_position[axis] = walk[axis] / spacing_m[axis]
            passed, progress_voxels, alpha = step_progress(position[env], new_position, target[env], spacing_m, ndim,
                                                           voxel)
            c1, c2 = knots[2, 1], knots[2, 2]
            new_depth = depth[env] + step_mm
            connected = False
            if connect_goal:
                goal = np.zeros(3)
                for axis in range(ndim):
                    goal[axis] = target[env, axis] * spacing_m[axis]
                connected = ramped_connects(walk, c1, c2, new_depth, goal, rate[env], kappa[env], ndim, sub_mm,
                                            step_mm / _STEP_SAMPLES, spacing_m, occupancy, clearance, offsets[m],
                                            padded_shape[m], pad, clip_mm, radius_mm[m], sure_free[m], knots, pieces)
            if passed <= goal_radius_mm or connected:
                reward = kw
                terminated = True
            else:
                ps = padded_shape[m]
                clearance_mm = clearance_at_index(clearance, offsets[m], ps[0], ps[1], ps[2], pad, ndim,
                                                  new_position[0], new_position[1], new_position[2], clip_mm)
                reward = bend_reward(params, progress_voxels, alpha, fractions[a], clearance_mm, radius_mm[m], voxel)
            for axis in range(3):
                position[env, axis] = new_position[axis]
                heading[env, axis] = walk[3 + axis]
            frame[env, :] = walk
            curvature[env, 0], curvature[env, 1] = c1, c2
            depth[env] = new_depth
            previous_action[env] = a
        else:
            failed = True
            reward = failure_reward(params, position[env], target[env], spacing_m, ndim, voxel)
        if record_step(env, reward, terminated, failed, max_steps, steps, episode_return, reward_out, terminated_out,
                       truncated_out, final_return, final_length, final_success):
            if auto_reset:
                _reset_ramped(env, rng_state, start_cells, start_ranges, target_cells, target_ranges, offsets,
                              padded_shape, spacing, pad, ndim, cone_rad, goal_radius_mm, map_id, position, heading,
                              target, previous_action, steps, episode_return, fractions, arc_tables, kappa,
                              device_params, ramp_params, step_mm, occupancy, clearance, clip_mm, radius_mm, sure_free,
                              frame, curvature, depth, rate)
            else:
                finished[env] = True
        _observe_ramped(env, pad, fractions, axes, occupancy, clearance, offsets, padded_shape, spacing, clip_mm,
                        radius_mm, sure_free, ndim, lookahead_steps, kappa, device_params, ramp_params, step_mm, map_id,
                        position, heading, target, previous_action, frame, curvature, depth, rate, patch_out,
                        vector_out, mask_out, key_out)


@numba.njit(cache=True, parallel=True)
def _reset_ramped_selected(selected, pad, fractions, axes, arc_tables, occupancy, clearance, offsets, padded_shape,
                           spacing, clip_mm, radius_mm, sure_free, ndim, lookahead_steps, kappa, device_params,
                           ramp_params, step_mm, cone_rad, goal_radius_mm, start_cells, start_ranges, target_cells,
                           target_ranges, rng_state, map_id, position, heading, target, previous_action, steps,
                           episode_return, finished, frame, curvature, depth, rate, patch_out, vector_out, mask_out,
                           key_out):
    for env in numba.prange(selected.shape[0]):
        if selected[env]:
            _reset_ramped(env, rng_state, start_cells, start_ranges, target_cells, target_ranges, offsets, padded_shape,
                          spacing, pad, ndim, cone_rad, goal_radius_mm, map_id, position, heading, target,
                          previous_action, steps, episode_return, fractions, arc_tables, kappa, device_params,
                          ramp_params, step_mm, occupancy, clearance, clip_mm, radius_mm, sure_free, frame, curvature,
                          depth, rate)
            finished[env] = False
            _observe_ramped(env, pad, fractions, axes, occupancy, clearance, offsets, padded_shape, spacing, clip_mm,
                            radius_mm, sure_free, ndim, lookahead_steps, kappa, device_params, ramp_params, step_mm,
                            map_id, position, heading, target, previous_action, frame, curvature, depth, rate,
                            patch_out, vector_out, mask_out, key_out)


@numba.njit(cache=True)
def _start_frames(envs, ndim, spacing, map_id, position, heading, start_depth, frame, curvature, depth):
    for env in envs:
        start_frame(env, ndim, spacing[map_id[env]], position, heading, start_depth, frame, curvature, depth)


@numba.njit(cache=True)
def ramped_steps(states, curvature, depth, actions, fractions, axes, ndim, kappa, rate, step_mm, sub_mm, knots, pieces,
                 counts):
    """The environment's step of each of N tips (``states`` (N, 12) in any mm frame, advanced in place,
    with their curvature and depth) under its action: the step's knots (N, PRIMITIVE_KNOTS,
    PROFILE_WIDTH), pieces (N, W, PIECE_WIDTH) and their counts (0 for a masked aim). A planner
    rebuilds its rollouts' curves in the user's grid with it."""
    for i in range(states.shape[0]):
        ok, a1, a2 = aim_of(actions[i], fractions, axes, ndim, states[i], kappa)
        counts[i] = 0
        if not ok:
            continue
        written = primitive_step(states[i], curvature[i, 0], curvature[i, 1], depth[i], a1, a2, rate, step_mm, sub_mm,
                                 knots[i], pieces[i])
        counts[i] = max(0, written)
        curvature[i, 0], curvature[i, 1] = knots[i, 2, 1], knots[i, 2, 2]
        depth[i] += step_mm


RAMPED_STATE_SPECS = {**STEER_STATE_SPECS, "frame": ((12,), "float64"), "curvature": ((2,), "float64"),
                      "depth": ((), "float64"), "rate": ((), "float64")}


class RampedSteeringEnv(SteeringCatheterEnv):
    """N steering environments whose curvature ramps at a bounded rate (see the module docstring).

    The interface of :class:`.steer_env.SteeringCatheterEnv`, plus ``set_rate`` (the device's rate,
    1/mm^2) and ``start_depth_mm`` (where a planner's tip starts along the insertion).
    """

    STATE_SPECS = RAMPED_STATE_SPECS

    def __init__(self, grids: Sequence[OccupancyGrid], n_envs: int, config: EnvConfig | None = None,
                 seed: int | Sequence[int] = 0, auto_reset: bool = True, regions: bool = True):
        config = (config or EnvConfig(ndim=grids[0].ndim if grids else 2, action_space="steer")).resolved()
        if config.curvature_rate_range_per_mm2 is None:
            raise PlannerInputError("RampedSteeringEnv needs an EnvConfig with curvature_rate_range_per_mm2")
        low, high = config.curvature_rate_range_per_mm2
        self.ramp_params = np.array([low, high, RAMP_SUB_MM, 0.0, 1.0], np.float64)
        super().__init__(grids, n_envs, config, seed=seed, auto_reset=auto_reset, regions=regions)

    def _arc_reset_draws(self, config: EnvConfig) -> int:
        # Hard starts redraw by the ramped connection here; steer_env's own redraws (by the arc) are off.
        self.ramp_params[RP_RESET_DRAWS] = super()._arc_reset_draws(config)
        return 1

    def _ramp_arrays(self):
        return self.frame, self.curvature, self.depth, self.rate

    def set_rate(self, rate_per_mm2, envs=None) -> None:
        """Set the curvature rate bound (1/mm^2) of the given environments (default all) until their
        next reset draws one. Observe afterwards."""
        envs = np.arange(self.n_envs) if envs is None else np.asarray(envs, np.int64)
        values = np.broadcast_to(np.asarray(rate_per_mm2, float), envs.shape)
        if not np.all(values > 0):
            raise PlannerInputError(f"the steering environment's curvature rate must be positive, got {rate_per_mm2}")
        self.rate[envs] = values

    @property
    def start_depth_mm(self) -> float:
        return float(self.ramp_params[RP_START_DEPTH_MM])

    @start_depth_mm.setter
    def start_depth_mm(self, value: float) -> None:
        self.ramp_params[RP_START_DEPTH_MM] = float(value)

    def _observe_envs(self, envs: np.ndarray) -> None:
        maps = self.maps
        _observe_ramped_selected(np.asarray(envs, np.int64), maps.pad, self.fractions, self.axes, maps.occupancy,
                                 maps.clearance, maps.offsets, maps.padded_shape, maps.spacing,
                                 self.config.clearance_clip_mm, maps.catheter_radius_mm, maps.clearance_sure_free,
                                 self.ndim, self.config.lookahead_steps, self.kappa, self.device_params,
                                 self.ramp_params, self.step_mm, self.map_id, self.position, self.heading, self.target,
                                 self.previous_action, *self._ramp_arrays(), self.patch_rows, self.vector,
                                 self.action_mask, self._patch_key)

    def _restart_frames(self, envs: np.ndarray) -> None:
        """Tips whose position or heading was set from outside start straight there."""
        _start_frames(np.asarray(envs, np.int64), self.ndim, self.maps.spacing, self.map_id, self.position,
                      self.heading, self.start_depth_mm, self.frame, self.curvature, self.depth)

    def reset(self, seed: int | Sequence[int] | None = None, env_mask: np.ndarray | None = None) -> dict:
        selected = self._selected(seed, env_mask)
        maps = self.maps
        _reset_ramped_selected(selected, *self._kinematics(), self.ramp_params, self.step_mm, self.cone_rad,
                               self.goal_radius_mm, maps.start_cells, maps.start_ranges, maps.target_cells,
                               maps.target_ranges, self.rng_state, self.map_id, self.position, self.heading,
                               self.target, self.previous_action, self.steps, self.episode_return, self.finished,
                               *self._ramp_arrays(), self.patch_rows, self.vector, self.action_mask, self._patch_key)
        return self.observation()

    def step(self, actions: np.ndarray) -> tuple[dict, np.ndarray, np.ndarray, np.ndarray, dict]:
        _step_ramped(self._checked_actions(actions), *self._step_maps(), self.ramp_params, self.step_mm,
                     *self._step_episodes(), *self._ramp_arrays(), *self._step_outputs())
        return self._step_result()

    def draw_headings(self, envs: Sequence[int], seed: int) -> None:
        envs = np.asarray([int(env) for env in envs], np.int64)
        super().draw_headings(envs, seed)      # observes with the old frames; the frames follow, then observe again
        self._restart_frames(envs)
        self._observe_envs(envs)

    def set_states(self, envs: Sequence[int], map_index: int, positions_ijk, targets_ijk, headings=None,
                   previous_action: int = -1) -> None:
        envs = np.asarray([int(env) for env in envs], np.int64)
        super().set_states(envs, map_index, positions_ijk, targets_ijk, headings, previous_action)
        self._restart_frames(envs)
        self._observe_envs(envs)
