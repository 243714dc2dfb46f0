"""The paper's MDP (section III-A, III-E) as a batched environment: N agents step together.

State: a free grid cell. Actions: the 8 (2D) or 26 (3D) unit moves, in the order of
:func:`CatheterRLPlannerLib.planning.astar.neighbour_offsets`. A move into an occupied cell (the
configuration space, so the catheter's radius is respected) or out of the grid is inadmissible, and
so is a diagonal move past an occupied cell of its box (squeezing between obstacle cells that touch
at a corner), as for A*.

Inadmissible moves: every observation carries an ``action_mask`` of the admissible moves, and the
intended use is masking (the policy never picks a masked move). A masked move that is taken anyway
leaves the agent where it is and costs ``invalid_action_penalty``; the step still counts.

Episodes: each episode draws a map from the environment's maps, a target cell from the target
region and a start cell from the entry region (or from all free cells, ``start_region="free"`` /
``target_region="free"``, the paper's training strategy III-G), both inside the free-space
component that holds most of the target region, so every episode is solvable. An episode ends
(``terminated``) when the agent steps onto the target cell (or within ``goal_tolerance_mm`` of it),
and is cut (``truncated``) after ``max_steps`` steps. Ended environments reset themselves (unless
``auto_reset=False``, as the single gymnasium environment uses); the finished episode's return,
length and success are reported in the step's ``info``.

Reward (eq. 11, Table I): ``+kw`` on reaching the target, otherwise
``-k1 D(s', G) - k2 exp(alpha / pi) - k3 beta / (pi / 2) - kobst [d_m(s') <= 1 voxel]`` where D is the
distance from the new cell to the target in voxels, alpha the angle between the move and the
vector from the current cell to the target, beta the angle between this move and the previous one
(0 on an episode's first move), and d_m the distance from the catheter's surface to the nearest
obstacle (clearance minus catheter radius; with a zero radius this is the paper's d_m). Angles and
distances are physical (mm) and converted to voxels by the grid's mean spacing.

Observations (``observation="egocentric"`` or ``"frame"``):

* ``egocentric``: a local patch (channels: occupancy, clearance / ``clearance_clip_mm``, target) of
  side ``2 * patch_radius + 1`` around the agent, and a vector: unit direction to the target,
  distance to the target / 100 mm, previous move one-hot. It depends only on the neighbourhood, so
  one model can run on any anatomy and grid size.
* ``frame``: the paper's frame, the whole map downsampled to ``frame_size`` (max-pooled occupancy)
  with the agent and target marked (channels: occupancy, agent, target), plus the same vector.

Everything runs in one compiled kernel per call (numba) with no Python loop over environments.
Each environment has its own random stream (splitmix64), so environment i of a batch seeded with
``seeds[i]`` behaves exactly like a single environment seeded with ``seeds[i]``. The observation
arrays are reused between steps: copy them if you keep them.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Sequence

import numba
import numpy as np

from ..anatomy.grid import OccupancyGrid
from ..errors import PlannerInputError
from ..planning.astar import neighbour_offsets
from ..planning.base import connectivity_labels

OBSERVATIONS = ("egocentric", "frame")
REGIONS = ("entry", "target", "free")
ACTION_SPACES = ("grid", "steer")


@dataclass
class EnvConfig:
    ndim: int = 2
    observation: str = "egocentric"
    patch_radius: int | None = None        # default 7 in 2D (15 x 15), 4 in 3D (9 x 9 x 9)
    frame_size: int | None = None          # default 64 in 2D, 32 in 3D
    clearance_clip_mm: float = 10.0
    max_steps: int | None = None           # default 3 x the map diagonal in voxels
    start_region: str = "entry"
    target_region: str = "target"
    goal_tolerance_mm: float = 0.0
    invalid_action_penalty: float = 1.0
    kw: float = 6.0
    k1: float = 1.0 / 32.0
    k2: float = 1.0 / 5.0
    k3: float = 1.0 / 2.0
    kobst: float = 1.0 / 2.0
    obstacle_distance_voxels: float = 1.0
    # --- the steering action space (rl.steer_env; "grid" is the paper's cell moves) --------------
    action_space: str = "grid"
    kappa_max_per_mm: float = 0.014         # the catheter's curvature limit: the largest bend
    bend_levels: tuple[float, ...] = (0.5, 1.0)   # bends, as fractions of kappa_max
    step_voxels: float = 1.0                # arc length of one step
    heading_cone_deg: float = 30.0          # episodes start heading within this cone of the target
    k_bend: float = 0.1                     # the cost of a full bend (replaces beta)
    k_progress: float = 0.5                 # reward per voxel of progress to the target (replaces k1 D)
    lookahead_steps: int = 12               # how far the per-bend look-ahead feature looks

    def resolved(self) -> "EnvConfig":
        config = EnvConfig(**asdict(self))
        if config.ndim not in (2, 3):
            raise PlannerInputError(f"ndim must be 2 or 3, got {config.ndim}")
        if config.observation not in OBSERVATIONS:
            raise PlannerInputError(f"observation must be one of {OBSERVATIONS}, got {config.observation!r}")
        for name in ("start_region", "target_region"):
            if getattr(config, name) not in REGIONS:
                raise PlannerInputError(f"{name} must be one of {REGIONS}, got {getattr(config, name)!r}")
        if config.patch_radius is None:
            config.patch_radius = 7 if config.ndim == 2 else 4
        if config.frame_size is None:
            config.frame_size = 64 if config.ndim == 2 else 32
        if config.patch_radius < 1 or config.frame_size < 4:
            raise PlannerInputError("patch_radius must be >= 1 and frame_size >= 4")
        if config.action_space not in ACTION_SPACES:
            raise PlannerInputError(f"action_space must be one of {ACTION_SPACES}, got {config.action_space!r}")
        config.bend_levels = tuple(float(level) for level in config.bend_levels)
        if config.action_space == "steer":
            if not config.kappa_max_per_mm > 0 or not config.step_voxels > 0:
                raise PlannerInputError("kappa_max_per_mm and step_voxels must be positive")
            if not config.bend_levels or not all(0 < level <= 1 for level in config.bend_levels):
                raise PlannerInputError(f"bend_levels must be fractions in (0, 1], got {config.bend_levels}")
            if config.lookahead_steps < 1:
                raise PlannerInputError(f"lookahead_steps must be >= 1, got {config.lookahead_steps}")
            if not 0 <= config.heading_cone_deg < 90:
                raise PlannerInputError(f"heading_cone_deg must be in [0, 90), got {config.heading_cone_deg}")
        return config

    @property
    def action_count(self) -> int:
        if self.action_space == "steer":
            from .steer_env import steering_actions
            return len(steering_actions(self.ndim, self.bend_levels)[0])
        return 8 if self.ndim == 2 else 26

    @property
    def vector_size(self) -> int:
        if self.action_space == "steer":      # direction, distance, heading, offset in the cell; per action
            return 3 * self.ndim + 1 + 3 * self.action_count     # the previous one-hot, look-ahead and aim
        return self.ndim + 1 + self.action_count


# --------------------------------------------------------------------------------------------
# Reward, in plain numpy: the reference the compiled kernel is tested against
# --------------------------------------------------------------------------------------------
def reward_terms(cell, next_cell, target_cell, previous_move, spacing_mm, clearance_next_mm, catheter_radius_mm,
                 config: EnvConfig) -> dict:
    """The terms of eq. 11 for one admissible move (``previous_move`` None on the first step)."""
    spacing = np.asarray(spacing_mm, dtype=float)
    voxel = float(spacing.mean())
    cell, next_cell, target = (np.asarray(v, dtype=float) for v in (cell, next_cell, target_cell))
    move_mm = (next_cell - cell) * spacing
    to_target_mm = (target - cell) * spacing
    distance_voxels = float(np.linalg.norm((target - next_cell) * spacing)) / voxel

    def angle(u, v):
        nu, nv = np.linalg.norm(u), np.linalg.norm(v)
        if nu == 0 or nv == 0:
            return 0.0
        return float(np.arccos(np.clip(np.dot(u, v) / (nu * nv), -1.0, 1.0)))

    alpha = angle(move_mm, to_target_mm)
    beta = 0.0 if previous_move is None else angle(move_mm, np.asarray(previous_move, float) * spacing)
    near_obstacle = (clearance_next_mm - catheter_radius_mm) <= config.obstacle_distance_voxels * voxel + 1e-4
    terms = {"distance": -config.k1 * distance_voxels, "alpha": -config.k2 * math.exp(alpha / math.pi),
             "beta": -config.k3 * beta / (math.pi / 2), "obstacle": -config.kobst if near_obstacle else 0.0,
             "alpha_rad": alpha, "beta_rad": beta, "distance_voxels": distance_voxels}
    terms["total"] = terms["distance"] + terms["alpha"] + terms["beta"] + terms["obstacle"]
    return terms


# --------------------------------------------------------------------------------------------
# Maps, packed for the kernel
# --------------------------------------------------------------------------------------------
@dataclass
class MapSet:
    """Every map of an environment padded and concatenated into flat arrays (3D layout; 2D has k = 1)."""

    occupancy: np.ndarray       # uint8, 1 = occupied or outside the grid
    clearance: np.ndarray       # float32, clearance / clip, 0 outside
    offsets: np.ndarray         # (M,) start of each map in the flat arrays
    padded_shape: np.ndarray    # (M, 3)
    shape: np.ndarray           # (M, 3) unpadded
    spacing: np.ndarray         # (M, 3) mm; the k spacing of a 2D map is unused
    start_cells: np.ndarray     # flat (padded) indices of start cells of all maps
    start_ranges: np.ndarray    # (M, 2) [begin, end) into start_cells
    target_cells: np.ndarray
    target_ranges: np.ndarray
    frames: np.ndarray          # (M, F, F[, F]) float32 downsampled occupancy
    catheter_radius_mm: np.ndarray  # (M,)
    # (M,) a stored (normalised) clearance at least this large at a cell proves every point whose
    # interpolation uses that cell at least the catheter radius away: the radius plus the largest
    # step between neighbouring cells of the map (rl.steer_env._free_at).
    clearance_sure_free: np.ndarray
    pad: int
    grids: list = field(default_factory=list, repr=False)

    @classmethod
    def from_grids(cls, grids: Sequence[OccupancyGrid], config: EnvConfig, regions: bool = True) -> "MapSet":
        """``regions=False`` skips the start/target regions (and their connectivity analysis): for
        planners that place the agent and target themselves with ``set_state``."""
        if not grids:
            raise PlannerInputError("the environment needs at least one map")
        pad = config.patch_radius if config.observation == "egocentric" else 1
        occupancy, clearance, starts, targets, frames = [], [], [], [], []
        offsets, padded_shapes, shapes, spacings, start_ranges, target_ranges, radii = [], [], [], [], [], [], []
        sure_free = []
        total = 0
        for index, grid in enumerate(grids):
            if grid.ndim != config.ndim:
                raise PlannerInputError(f"map {index} is {grid.ndim}D; this environment is {config.ndim}D")
            free = grid.free
            if not regions:
                start_region = np.zeros(grid.shape, dtype=bool)
                start_region[tuple(np.argwhere(free)[0])] = True
                goal_region = start_region
            else:
                start_region, goal_region = _regions(grid, free, config, index)
            to3 = (lambda a: a[..., None]) if grid.ndim == 2 else (lambda a: a)
            pad_width = [(pad, pad)] * grid.ndim + ([(0, 0)] if grid.ndim == 2 else [])
            occ = np.pad(to3(grid.occupancy.astype(np.uint8)), pad_width, constant_values=1)
            stored = to3(np.minimum(grid.clearance_mm, config.clearance_clip_mm) / config.clearance_clip_mm)
            clr = np.pad(stored, pad_width, constant_values=0.0).astype(np.float32)
            padded_shape = np.asarray(occ.shape)
            strides = np.array([padded_shape[1] * padded_shape[2], padded_shape[2], 1])
            lead = np.array([pad] * grid.ndim + ([0] if grid.ndim == 2 else []))

            def flat(mask):
                cells = np.argwhere(to3(mask)) + lead
                return (cells @ strides + total).astype(np.int64)

            start_ranges.append((sum(len(s) for s in starts), sum(len(s) for s in starts) + int(start_region.sum())))
            starts.append(flat(start_region))
            target_ranges.append((sum(len(t) for t in targets), sum(len(t) for t in targets) + int(goal_region.sum())))
            targets.append(flat(goal_region))
            frames.append(_downsample_max(grid.occupancy, config.frame_size))
            occupancy.append(occ.ravel())
            clearance.append(clr.ravel())
            offsets.append(total)
            padded_shapes.append(padded_shape)
            shapes.append(list(grid.shape) + ([1] if grid.ndim == 2 else []))
            spacings.append(list(grid.spacing_mm) + ([1.0] if grid.ndim == 2 else []))
            radii.append(grid.catheter_radius_mm)
            # A little above the bound, so that rounding in the interpolation can never matter.
            sure_free.append(grid.catheter_radius_mm / config.clearance_clip_mm
                             + largest_neighbour_step(stored.astype(np.float32)) + 1e-6)
            total += occ.size
        return cls(occupancy=np.concatenate(occupancy), clearance=np.concatenate(clearance),
                   offsets=np.asarray(offsets, np.int64),
                   padded_shape=np.asarray(padded_shapes, np.int64), shape=np.asarray(shapes, np.int64),
                   spacing=np.asarray(spacings, np.float64), start_cells=np.concatenate(starts),
                   start_ranges=np.asarray(start_ranges, np.int64), target_cells=np.concatenate(targets),
                   target_ranges=np.asarray(target_ranges, np.int64), frames=np.stack(frames).astype(np.float32),
                   catheter_radius_mm=np.asarray(radii, np.float64),
                   clearance_sure_free=np.asarray(sure_free, np.float64), pad=pad, grids=list(grids))


def _regions(grid: OccupancyGrid, free: np.ndarray, config: EnvConfig, index: int) -> tuple[np.ndarray, np.ndarray]:
    """Start and target regions inside the free component that holds most of the target region."""
    labels = connectivity_labels(free)
    target_mask = grid.masks.get("target", np.zeros(grid.shape, bool)) & free
    if target_mask.any():
        component = np.bincount(labels[target_mask]).argmax()
    else:
        sizes = np.bincount(labels.ravel())
        sizes[0] = 0
        component = sizes.argmax()
    reachable = labels == component
    regions = {"free": reachable, "target": target_mask & reachable,
               "entry": grid.masks.get("entry", np.zeros(grid.shape, bool)) & reachable}
    start_region, goal_region = regions[config.start_region], regions[config.target_region]
    if not start_region.any() or not goal_region.any():
        raise PlannerInputError(f"map {index} has no reachable {config.start_region} or "
                                f"{config.target_region} cells; pick other regions or another map")
    return start_region, goal_region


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


def _downsample_max(occupancy: np.ndarray, size: int) -> np.ndarray:
    """Max-pool a map to ``size`` per axis (an obstacle never disappears from the frame)."""
    out = np.zeros((size,) * occupancy.ndim, dtype=np.float32)
    index = np.indices(occupancy.shape).reshape(occupancy.ndim, -1)
    scaled = tuple((index[axis] * size // occupancy.shape[axis]) for axis in range(occupancy.ndim))
    np.maximum.at(out, scaled, occupancy.ravel().astype(np.float32))
    return out


# --------------------------------------------------------------------------------------------
# The compiled kernel
# --------------------------------------------------------------------------------------------
@numba.njit(cache=True, inline="always")
def _next_random(rng_state, env):
    """splitmix64: one 64-bit draw from environment ``env``'s own stream, as a float in [0, 1)."""
    rng_state[env] += np.uint64(0x9E3779B97F4A7C15)
    z = rng_state[env]
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    z = z ^ (z >> np.uint64(31))
    return float(z >> np.uint64(11)) * (1.0 / 9007199254740992.0)


@numba.njit(cache=True)
def _unflatten(flat, offset, padded_shape, out):
    local = flat - offset
    plane = padded_shape[1] * padded_shape[2]
    out[0] = local // plane
    local -= out[0] * plane
    out[1] = local // padded_shape[2]
    out[2] = local - out[1] * padded_shape[2]


@numba.njit(cache=True)
def _reset_env(env, rng_state, map_count, start_cells, start_ranges, target_cells, target_ranges, offsets,
               padded_shape, map_id, position, target, previous_action, steps, episode_return):
    m = int(_next_random(rng_state, env) * map_count)
    begin, end = target_ranges[m, 0], target_ranges[m, 1]
    target[env] = target_cells[begin + int(_next_random(rng_state, env) * (end - begin))]
    begin, end = start_ranges[m, 0], start_ranges[m, 1]
    # A start on the target would end the episode before it begins: draw again.
    for _ in range(64):
        position[env] = start_cells[begin + int(_next_random(rng_state, env) * (end - begin))]
        if position[env] != target[env]:
            break
    map_id[env] = m
    previous_action[env] = -1
    steps[env] = 0
    episode_return[env] = 0.0


@numba.njit(cache=True, inline="always")
def _move_free(position, moves, a, stride_i, stride_j, occupancy):
    """Every cell of the move's box is free (see planning.base.move_box_offsets)."""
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


@numba.njit(cache=True, inline="always")
def _write_direction(env, ndim, to_target_mm, vector_out):
    """The vector's first ndim + 1 entries: unit direction to the target and distance / 100 mm."""
    norm = 0.0
    for axis in range(ndim):
        norm += to_target_mm[axis] * to_target_mm[axis]
    norm = math.sqrt(norm)
    for axis in range(ndim):
        vector_out[env, axis] = to_target_mm[axis] / norm if norm > 0 else 0.0
    vector_out[env, ndim] = norm / 100.0


@numba.njit(cache=True)
def _copy_patch(env, centre, pad, ndim, stride_i, stride_j, occupancy, clearance, goal_offset, patch_out):
    """The egocentric patch around flat (padded) index ``centre``: occupancy, clearance, and the
    target channel marking the target cell (``goal_offset`` cells from the centre) when inside."""
    radius = pad
    side = 2 * radius + 1
    k_radius = radius if ndim == 3 else 0
    k_side = 2 * k_radius + 1
    flat_patch = patch_out.reshape(patch_out.shape[0], 3, side * side * k_side)
    out_index = 0
    for di in range(-radius, radius + 1):
        for dj in range(-radius, radius + 1):
            row = centre + di * stride_i + dj * stride_j
            for dk in range(-k_radius, k_radius + 1):
                flat_patch[env, 0, out_index] = occupancy[row + dk]
                flat_patch[env, 1, out_index] = clearance[row + dk]
                flat_patch[env, 2, out_index] = 0.0
                out_index += 1
    inside = True
    goal_index = 0
    for axis in range(ndim):
        r = radius if axis < 2 else k_radius
        if goal_offset[axis] < -r or goal_offset[axis] > r:
            inside = False
        goal_index = goal_index * (side if axis < 2 else k_side) + goal_offset[axis] + r
    if inside:
        flat_patch[env, 2, goal_index] = 1.0


@numba.njit(cache=True)
def _observe(env, mode, pad, moves, occupancy, clearance, offsets, padded_shape, shape, spacing, frames,
             map_id, position, target, previous_action, patch_out, vector_out, mask_out, cell, goal):
    m = map_id[env]
    offset = offsets[m]
    ps = padded_shape[m]
    stride_i = ps[1] * ps[2]
    stride_j = ps[2]
    _unflatten(position[env], offset, ps, cell)
    _unflatten(target[env], offset, ps, goal)
    ndim = 2 if moves.shape[0] == 8 else 3
    # Admissible moves.
    for a in range(moves.shape[0]):
        mask_out[env, a] = _move_free(position[env], moves, a, stride_i, stride_j, occupancy)
    # Vector: direction to target (unit, mm), distance / 100 mm, previous move one-hot.
    to_target_mm = np.empty(3)
    goal_offset = np.empty(3, np.int64)
    for axis in range(ndim):
        to_target_mm[axis] = (goal[axis] - cell[axis]) * spacing[m, axis]
        goal_offset[axis] = goal[axis] - cell[axis]
    _write_direction(env, ndim, to_target_mm, vector_out)
    for a in range(moves.shape[0]):
        vector_out[env, ndim + 1 + a] = 0.0
    if previous_action[env] >= 0:
        vector_out[env, ndim + 1 + previous_action[env]] = 1.0
    if mode == 0:
        _copy_patch(env, position[env], pad, ndim, stride_i, stride_j, occupancy, clearance, goal_offset, patch_out)
    else:
        size = frames.shape[1]
        frame = frames[m].ravel()
        flat_frame = patch_out.reshape(patch_out.shape[0], 3, frame.shape[0])
        flat_frame[env, 0, :] = frame
        flat_frame[env, 1, :] = 0.0
        flat_frame[env, 2, :] = 0.0
        agent_index = 0
        goal_index = 0
        for axis in range(ndim):
            unpadded_agent = cell[axis] - pad
            unpadded_goal = goal[axis] - pad
            agent_index = agent_index * size + (unpadded_agent * size) // shape[m, axis]
            goal_index = goal_index * size + (unpadded_goal * size) // shape[m, axis]
        flat_frame[env, 1, agent_index] = 1.0
        flat_frame[env, 2, goal_index] = 1.0


@numba.njit(cache=True, inline="always")
def _record_step(env, reward, terminated, failed, max_steps, steps, episode_return, reward_out, terminated_out,
                 truncated_out, final_return, final_length, final_success):
    """One step's reward and episode bookkeeping; True when the episode ended (reached, failed or
    at the step limit), with its return, length and success in the ``final_*`` outputs."""
    steps[env] += 1
    episode_return[env] += reward
    reward_out[env] = reward
    truncated = (not terminated) and (failed or steps[env] >= max_steps)
    terminated_out[env] = terminated
    truncated_out[env] = truncated
    if terminated or truncated:
        final_return[env] = episode_return[env]
        final_length[env] = steps[env]
        final_success[env] = terminated
        return True
    final_length[env] = 0
    return False


@numba.njit(cache=True, parallel=True)
def _step_all(actions, mode, pad, moves, occupancy, clearance, offsets, padded_shape, shape, spacing,
              frames, radius_mm, start_cells, start_ranges, target_cells, target_ranges, rng_state, map_id, position,
              target, previous_action, steps, episode_return, max_steps, params, auto_reset, reward_out,
              terminated_out, truncated_out, final_return, final_length, final_success, patch_out, vector_out,
              mask_out):
    """params: kw, k1, k2, k3, kobst, obstacle voxels, invalid penalty, goal tolerance mm, clearance clip mm."""
    kw, k1, k2, k3, kobst = params[0], params[1], params[2], params[3], params[4]
    obstacle_voxels, invalid_penalty, tolerance_mm, clip_mm = params[5], params[6], params[7], params[8]
    n_envs = actions.shape[0]
    ndim = 2 if moves.shape[0] == 8 else 3
    # Environments are independent (own random stream, own output rows): run them in parallel.
    for env in numba.prange(n_envs):
        cell = np.empty(3, np.int64)
        goal = np.empty(3, np.int64)
        m = map_id[env]
        ps = padded_shape[m]
        stride_i = ps[1] * ps[2]
        stride_j = ps[2]
        a = actions[env]
        _unflatten(position[env], offsets[m], ps, cell)
        _unflatten(target[env], offsets[m], ps, goal)
        voxel = 0.0
        for axis in range(ndim):
            voxel += spacing[m, axis]
        voxel /= ndim
        next_position = position[env] + moves[a, 0] * stride_i + moves[a, 1] * stride_j + moves[a, 2]
        terminated = False
        if not _move_free(position[env], moves, a, stride_i, stride_j, occupancy):
            reward = -invalid_penalty
        else:
            # Distances and angles in mm.
            distance_sq = 0.0
            to_goal_sq = 0.0
            move_sq = 0.0
            dot_goal = 0.0
            dot_previous = 0.0
            previous_sq = 0.0
            p = previous_action[env]
            for axis in range(ndim):
                move_mm = moves[a, axis] * spacing[m, axis]
                to_goal = (goal[axis] - cell[axis]) * spacing[m, axis]
                remaining = (goal[axis] - cell[axis] - moves[a, axis]) * spacing[m, axis]
                distance_sq += remaining * remaining
                to_goal_sq += to_goal * to_goal
                move_sq += move_mm * move_mm
                dot_goal += move_mm * to_goal
                if p >= 0:
                    previous_mm = moves[p, axis] * spacing[m, axis]
                    dot_previous += move_mm * previous_mm
                    previous_sq += previous_mm * previous_mm
            distance_mm = math.sqrt(distance_sq)
            if next_position == target[env] or distance_mm <= tolerance_mm:
                reward = kw
                terminated = True
            else:
                alpha = 0.0
                if to_goal_sq > 0:
                    c = dot_goal / math.sqrt(move_sq * to_goal_sq)
                    alpha = math.acos(min(1.0, max(-1.0, c)))
                beta = 0.0
                if p >= 0:
                    c = dot_previous / math.sqrt(move_sq * previous_sq)
                    beta = math.acos(min(1.0, max(-1.0, c)))
                reward = -k1 * distance_mm / voxel - k2 * math.exp(alpha / math.pi) - k3 * beta / (math.pi / 2)
                clearance_mm = clearance[next_position] * clip_mm
                # Clearance is stored as float32: compare with a tolerance far below a voxel.
                if clearance_mm - radius_mm[m] <= obstacle_voxels * voxel + 1e-4:
                    reward -= kobst
            position[env] = next_position
            previous_action[env] = a
        if _record_step(env, reward, terminated, False, max_steps, steps, episode_return, reward_out, terminated_out,
                        truncated_out, final_return, final_length, final_success) and auto_reset:
            _reset_env(env, rng_state, offsets.shape[0], start_cells, start_ranges, target_cells, target_ranges,
                       offsets, padded_shape, map_id, position, target, previous_action, steps, episode_return)
        _observe(env, mode, pad, moves, occupancy, clearance, offsets, padded_shape, shape, spacing,
                 frames, map_id, position, target, previous_action, patch_out, vector_out, mask_out, cell, goal)


@numba.njit(cache=True, parallel=True)
def _reset_selected(selected, mode, pad, moves, occupancy, clearance, offsets, padded_shape, shape,
                    spacing, frames, start_cells, start_ranges, target_cells, target_ranges, rng_state, map_id,
                    position, target, previous_action, steps, episode_return, patch_out, vector_out, mask_out):
    for env in numba.prange(selected.shape[0]):
        cell = np.empty(3, np.int64)
        goal = np.empty(3, np.int64)
        if selected[env]:
            _reset_env(env, rng_state, offsets.shape[0], start_cells, start_ranges, target_cells, target_ranges,
                       offsets, padded_shape, map_id, position, target, previous_action, steps, episode_return)
            _observe(env, mode, pad, moves, occupancy, clearance, offsets, padded_shape, shape, spacing,
                     frames, map_id, position, target, previous_action, patch_out, vector_out, mask_out, cell, goal)


@numba.njit(cache=True)
def _observe_all(mode, pad, moves, occupancy, clearance, offsets, padded_shape, shape, spacing, frames, map_id,
                 position, target, previous_action, patch_out, vector_out, mask_out):
    cell = np.empty(3, np.int64)
    goal = np.empty(3, np.int64)
    for env in range(position.shape[0]):
        _observe(env, mode, pad, moves, occupancy, clearance, offsets, padded_shape, shape, spacing, frames, map_id,
                 position, target, previous_action, patch_out, vector_out, mask_out, cell, goal)


STATE_SPECS = {"map_id": ((), "int64"), "position": ((), "int64"), "target": ((), "int64"),
               "previous_action": ((), "int64"), "steps": ((), "int64"), "episode_return": ((), "float64"),
               "rng_state": ((), "uint64")}


def _seed_state(seed: int) -> np.uint64:
    # Mix the user's seed so that nearby seeds give unrelated streams.
    return np.uint64(np.random.SeedSequence(int(seed)).generate_state(1, np.uint64)[0])


def env_class(config: EnvConfig):
    """The batched environment class of the config's action space: cell moves or steering."""
    if config.action_space == "steer":
        from .steer_env import SteeringCatheterEnv
        return SteeringCatheterEnv
    return BatchedCatheterEnv


def make_env(grids: Sequence[OccupancyGrid], n_envs: int, config: EnvConfig, seed: int | Sequence[int] = 0,
             auto_reset: bool = True, regions: bool = True):
    """The batched environment of the config's action space."""
    return env_class(config)(grids, n_envs, config, seed=seed, auto_reset=auto_reset, regions=regions)


def state_specs(config: EnvConfig) -> dict:
    """Per-environment state arrays (name -> (trailing shape, dtype)) of the config's environment."""
    return env_class(config).STATE_SPECS


class BatchedEnvironmentBase:
    """What both batched environments share: per-environment state arrays (``STATE_SPECS``), the
    observation and step outputs, seeding, action checks and checkpoints. Subclasses run kernels."""

    STATE_SPECS: dict = {}
    n_envs: int
    action_count: int

    def _attach_maps(self, grids, n_envs: int, config: EnvConfig, auto_reset: bool, regions: bool) -> None:
        if n_envs < 1:
            raise PlannerInputError(f"n_envs must be >= 1, got {n_envs}")
        self.config = config
        self.maps = MapSet.from_grids(grids, config, regions=regions)
        self.n_envs = int(n_envs)
        self.auto_reset = bool(auto_reset)
        self.max_distance_per_100mm = float(np.linalg.norm(self.maps.shape * self.maps.spacing, axis=1).max()) / 100.0

    def _step_limit(self, steps_per_diagonal_voxel: float) -> int:
        """``config.max_steps``, by default this many steps per voxel of the largest map's diagonal."""
        if self.config.max_steps is not None:
            return int(self.config.max_steps)
        diagonal = float(np.linalg.norm(self.maps.shape[:, :self.config.ndim], axis=1).max())
        return int(np.ceil(steps_per_diagonal_voxel * diagonal))

    def _allocate(self, patch_shape: tuple[int, ...], vector_size: int) -> None:
        n = self.n_envs
        self.patch = np.zeros((n,) + patch_shape, np.float32)
        self.vector = np.zeros((n, vector_size), np.float32)
        self.action_mask = np.zeros((n, self.action_count), np.bool_)
        for name, (shape, dtype) in self.STATE_SPECS.items():
            setattr(self, name, np.zeros((n,) + shape, dtype))
        self.previous_action[:] = -1
        self.reward = np.zeros(n, np.float64)
        self.terminated = np.zeros(n, np.bool_)
        self.truncated = np.zeros(n, np.bool_)
        self.final_return = np.zeros(n, np.float64)
        self.final_length = np.zeros(n, np.int64)
        self.final_success = np.zeros(n, np.bool_)

    def observation(self) -> dict:
        return {"patch": self.patch, "vector": self.vector, "action_mask": self.action_mask}

    def _selected(self, seed, env_mask) -> np.ndarray:
        """The environments to reset; ``seed`` reseeds their random streams."""
        selected = np.ones(self.n_envs, np.bool_) if env_mask is None else np.asarray(env_mask, np.bool_)
        if seed is not None:
            seeds = [int(seed) + i for i in range(self.n_envs)] if np.isscalar(seed) else [int(s) for s in seed]
            if len(seeds) != self.n_envs:
                raise PlannerInputError(f"{len(seeds)} seeds for {self.n_envs} environments")
            for env in np.flatnonzero(selected):
                self.rng_state[env] = _seed_state(seeds[env])
        return selected

    def _checked_actions(self, actions) -> np.ndarray:
        actions = np.asarray(actions, dtype=np.int64).reshape(self.n_envs)
        if actions.min() < 0 or actions.max() >= self.action_count:
            raise PlannerInputError(f"actions must be in 0..{self.action_count - 1}")
        return actions

    def _step_result(self) -> tuple[dict, np.ndarray, np.ndarray, np.ndarray, dict]:
        done = self.terminated | self.truncated
        info = {"episode_return": self.final_return, "episode_length": self.final_length,
                "episode_success": self.final_success, "done": done}
        return self.observation(), self.reward, self.terminated, self.truncated, info

    # --- saving and restoring (checkpoints) --------------------------------------------------
    def state_dict(self) -> dict[str, np.ndarray]:
        """Everything that defines the environments' future: episodes in progress and random streams."""
        return {name: getattr(self, name).copy() for name in self.STATE_SPECS}

    def load_state_dict(self, state: dict[str, np.ndarray]) -> dict:
        for name, (shape, _) in self.STATE_SPECS.items():
            values = np.asarray(state[name])
            if values.shape != (self.n_envs,) + shape:
                raise PlannerInputError(f"saved environment state '{name}' has shape {values.shape}, not "
                                        f"{(self.n_envs,) + shape}")
            getattr(self, name)[:] = values.astype(getattr(self, name).dtype)
        self._observe_all()
        return self.observation()

    def _observe_all(self) -> None:
        raise NotImplementedError

    def patch_keys(self) -> np.ndarray:
        """(N,) int64: environments with equal keys observe equal patches (a planner's rollouts
        share their encodings)."""
        raise NotImplementedError


class BatchedCatheterEnv(BatchedEnvironmentBase):
    """N environments stepping together on a set of maps (see the module docstring)."""

    STATE_SPECS = STATE_SPECS

    def __init__(self, grids: Sequence[OccupancyGrid], n_envs: int, config: EnvConfig | None = None,
                 seed: int | Sequence[int] = 0, auto_reset: bool = True, regions: bool = True):
        config = (config or EnvConfig(ndim=grids[0].ndim if grids else 2)).resolved()
        self._attach_maps(grids, n_envs, config, auto_reset, regions)
        moves = neighbour_offsets(config.ndim)
        self.moves = np.zeros((len(moves), 3), np.int64)
        self.moves[:, :config.ndim] = moves
        self.action_count = len(moves)
        self.max_steps = self._step_limit(3.0)
        self.mode = 0 if config.observation == "egocentric" else 1
        if self.mode == 0:
            side = 2 * config.patch_radius + 1
            self.patch_shape = (3,) + (side,) * config.ndim
        else:
            self.patch_shape = (3,) + (config.frame_size,) * config.ndim
        self._allocate(self.patch_shape, config.vector_size)
        self.params = np.array([config.kw, config.k1, config.k2, config.k3, config.kobst,
                                config.obstacle_distance_voxels, config.invalid_action_penalty,
                                config.goal_tolerance_mm, config.clearance_clip_mm], np.float64)
        self.reset(seed)

    # --- the kernel's shared arguments ----------------------------------------------------------
    def _map_args(self):
        maps = self.maps
        return (self.mode, maps.pad, self.moves, maps.occupancy, maps.clearance, maps.offsets,
                maps.padded_shape, maps.shape, maps.spacing, maps.frames)

    def _region_args(self):
        maps = self.maps
        return (maps.start_cells, maps.start_ranges, maps.target_cells, maps.target_ranges, self.rng_state,
                self.map_id, self.position, self.target, self.previous_action, self.steps, self.episode_return)

    def reset(self, seed: int | Sequence[int] | None = None, env_mask: np.ndarray | None = None) -> dict:
        """Start new episodes (all, or where ``env_mask``); ``seed`` reseeds those environments."""
        selected = self._selected(seed, env_mask)
        _reset_selected(selected, *self._map_args(), *self._region_args(), self.patch, self.vector, self.action_mask)
        return self.observation()

    def step(self, actions: np.ndarray) -> tuple[dict, np.ndarray, np.ndarray, np.ndarray, dict]:
        actions = self._checked_actions(actions)
        maps = self.maps
        _step_all(actions, *self._map_args(), maps.catheter_radius_mm, *self._region_args(), self.max_steps,
                  self.params, self.auto_reset, self.reward, self.terminated, self.truncated, self.final_return,
                  self.final_length, self.final_success, self.patch, self.vector, self.action_mask)
        return self._step_result()

    def _observe_all(self) -> None:
        _observe_all(*self._map_args(), self.map_id, self.position, self.target, self.previous_action, self.patch,
                     self.vector, self.action_mask)

    # --- introspection (for planners, tests and pictures) -----------------------------------
    def patch_keys(self) -> np.ndarray:
        # Both observations are functions of the agent's and the target's flat cells alone.
        return self.position * self.maps.occupancy.shape[0] + self.target

    def cells(self) -> tuple[np.ndarray, np.ndarray]:
        """Agent and target cells (unpadded grid indices, ndim columns) of every environment."""
        ndim, pad = self.config.ndim, self.maps.pad
        out = []
        for flat in (self.position, self.target):
            local = flat - self.maps.offsets[self.map_id]
            ps = self.maps.padded_shape[self.map_id]
            i = local // (ps[:, 1] * ps[:, 2])
            j = (local - i * ps[:, 1] * ps[:, 2]) // ps[:, 2]
            k = local - i * ps[:, 1] * ps[:, 2] - j * ps[:, 2]
            cells = np.stack([i - pad, j - pad, k - (pad if ndim == 3 else 0)], axis=1)[:, :ndim]
            out.append(cells)
        return out[0], out[1]

    def set_state(self, env: int, map_index: int, agent_cell, target_cell, previous_action: int = -1) -> None:
        """Place an environment's agent and target by hand (for planning rollouts and tests)."""
        maps = self.maps
        ps = maps.padded_shape[map_index]
        strides = np.array([ps[1] * ps[2], ps[2], 1])
        lead = np.array([maps.pad] * self.config.ndim + ([0] if self.config.ndim == 2 else []))

        def flat(cell):
            full = np.zeros(3, np.int64)
            full[:self.config.ndim] = cell
            return int(maps.offsets[map_index] + (full + lead) @ strides)

        self.map_id[env] = map_index
        self.position[env] = flat(agent_cell)
        self.target[env] = flat(target_cell)
        self.previous_action[env] = previous_action
        self.steps[env] = 0
        self.episode_return[env] = 0.0
        cell, goal = np.empty(3, np.int64), np.empty(3, np.int64)
        _observe(env, *self._map_args(), self.map_id, self.position, self.target, self.previous_action, self.patch,
                 self.vector, self.action_mask, cell, goal)
