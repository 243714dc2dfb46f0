"""What both RL environments share: the config, the packed maps, the base class and shared kernels.

* :class:`EnvConfig`: one dataclass for the grid-move MDP (:mod:`.grid_env`) and the steering MDP
  (:mod:`.steer_env`), with the two action spaces' definitions;
* :class:`MapSet`: every map of an environment padded and packed into flat arrays for the kernels;
* :class:`BatchedEnvironmentBase`: per-environment state arrays, observation and step outputs,
  seeding, action checks and checkpoints;
* compiled helpers both environments' kernels call: the per-environment random stream
  (:func:`next_random`), the egocentric patch (:func:`copy_patch`), the direction features and the
  episode bookkeeping (:func:`record_step`).

Validity (which cells, moves and points are allowed) is :mod:`..space.validity`'s.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Sequence

import numba
import numpy as np

from ..anatomy.grid import OccupancyGrid
from ..errors import PlannerInputError
from ..space.gridgraph import (connectivity_labels, from_padded_flat, largest_neighbour_step, padded_strides,
                              to_padded_flat)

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
    # One policy for many devices: each episode draws its curvature limit log-uniformly from this
    # range (a planner sets the device's), and the observation carries it and the catheter radius.
    kappa_range_per_mm: tuple[float, float] | None = None
    observe_device: bool = False            # the vector carries the limit and the radius (steering)
    connect_goal: bool = False              # steering: success once one arc within the limit reaches the target
    # Steering with connect_goal: an episode whose start already connects is drawn again (rl.steer_env),
    # so that training is spent where the policy's steering is what the planner uses.
    hard_starts: bool = False
    # Steering with a curvature that ramps (rl.ramped_env): each episode draws its rate bound (1/mm^2)
    # log-uniformly from this range; None bends at once (rl.steer_env).
    curvature_rate_range_per_mm2: tuple[float, float] | None = None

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
            if config.hard_starts and not config.connect_goal:
                raise PlannerInputError("hard_starts redraws episodes whose start already connects: it needs connect_goal")
            if config.kappa_range_per_mm is not None:
                low, high = (float(v) for v in config.kappa_range_per_mm)
                if not 0 < low <= high:
                    raise PlannerInputError(f"kappa_range_per_mm must be 0 < low <= high, got {config.kappa_range_per_mm}")
                config.kappa_range_per_mm = (low, high)
            if config.curvature_rate_range_per_mm2 is not None:
                low, high = (float(v) for v in config.curvature_rate_range_per_mm2)
                if not 0 < low <= high < math.inf:
                    raise PlannerInputError("curvature_rate_range_per_mm2 must be 0 < low <= high < inf, got "
                                            f"{config.curvature_rate_range_per_mm2}")
                config.curvature_rate_range_per_mm2 = (low, high)
        elif config.curvature_rate_range_per_mm2 is not None:
            raise PlannerInputError("curvature_rate_range_per_mm2 is a steering option (action_space='steer')")
        return config

    @property
    def action_count(self) -> int:
        if self.action_space == "steer":
            return len(steering_actions(self.ndim, self.bend_levels)[0])
        return 8 if self.ndim == 2 else 26

    @property
    def bend_features_index(self) -> int:
        """Steering: where the vector's per-action look-ahead (then aim) block begins (A values each)."""
        return 3 * self.ndim + 1 + self.action_count + (2 if self.observe_device else 0)

    @property
    def vector_size(self) -> int:
        if self.action_space == "steer":      # direction, distance, heading, offset in the cell, the previous
            # action's one-hot, the device (limit, radius) when observed, per action the look-ahead and aim,
            # and with a rate the curvature (ndim) and the rate's reach per step
            ramp = self.ndim + 1 if self.curvature_rate_range_per_mm2 is not None else 0
            return self.bend_features_index + 2 * self.action_count + ramp
        return self.ndim + 1 + self.action_count


def steering_actions(ndim: int, bend_levels: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """(A,) bend fractions of kappa_max and (A, 3) bend axes: 2D a sign in column 0 (+1 = towards
    +j from +i, counter-clockwise), 3D a unit grid axis. Action 0 goes straight."""
    fractions, axes = [0.0], [(0.0, 0.0, 0.0)]
    for level in bend_levels:
        if ndim == 2:
            directions = [(1.0, 0.0, 0.0), (-1.0, 0.0, 0.0)]
        else:
            directions = [tuple(float(s) if i == axis else 0.0 for i in range(3))
                          for axis in range(3) for s in (1, -1)]
        for direction in directions:
            fractions.append(float(level))
            axes.append(direction)
    return np.asarray(fractions, np.float64), np.asarray(axes, np.float64)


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
    # step between neighbouring cells of the map (space.validity.point_free).
    clearance_sure_free: np.ndarray
    pad: int
    grids: list = field(default_factory=list, repr=False)

    def flat_index(self, map_index: int, cells) -> np.ndarray:
        """Flat indices into the packed arrays of map ``map_index``'s cells (..., ndim)."""
        ndim = self.grids[0].ndim
        cells = np.asarray(cells, np.int64)
        full = np.zeros(cells.shape[:-1] + (3,), np.int64)
        full[..., :ndim] = cells
        strides, lead = _layout(self.padded_shape[map_index], self.pad, ndim)
        return to_padded_flat(full, strides, lead, int(self.offsets[map_index]))

    def cells_of(self, map_index: int, flat) -> np.ndarray:
        """The inverse of :meth:`flat_index`: (..., ndim) cells of flat indices into map ``map_index``."""
        ndim = self.grids[0].ndim
        _, lead = _layout(self.padded_shape[map_index], self.pad, ndim)
        return from_padded_flat(flat, self.padded_shape[map_index], lead, int(self.offsets[map_index]))[..., :ndim]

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
            strides, lead = _layout(padded_shape, pad, grid.ndim)

            def flat(mask):
                return to_padded_flat(np.argwhere(to3(mask)), strides, lead, total)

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


def _layout(padded_shape, pad: int, ndim: int) -> tuple[np.ndarray, np.ndarray]:
    """(strides, lead padding) of a map's 3D padded layout (a 2D map is one cell thick, unpadded in k)."""
    return padded_strides(padded_shape), np.array([pad] * ndim + [0] * (3 - ndim), np.int64)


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


def _downsample_max(occupancy: np.ndarray, size: int) -> np.ndarray:
    """Max-pool a map to ``size`` per axis (an obstacle never disappears from the frame)."""
    # Cell c of an axis of n cells falls in bin c * size // n; the bins are pooled one axis at a
    # time (a max of maxes), empty bins (size > n) staying 0.
    out = np.asarray(occupancy, np.float32)
    for axis in range(out.ndim):
        n = out.shape[axis]
        bins = np.arange(n) * size // n
        present = np.unique(bins)
        pooled = np.maximum.reduceat(out, np.searchsorted(bins, present), axis=axis)
        shape = list(out.shape)
        shape[axis] = size
        full = np.zeros(shape, np.float32)
        index = [slice(None)] * out.ndim
        index[axis] = present
        full[tuple(index)] = pooled
        out = full
    return out


# --------------------------------------------------------------------------------------------
# Compiled helpers shared by both environments' kernels
# --------------------------------------------------------------------------------------------
@numba.njit(cache=True, inline="always")
def next_random(rng_state, env):
    """splitmix64: one 64-bit draw from environment ``env``'s own stream, as a float in [0, 1)."""
    rng_state[env] += np.uint64(0x9E3779B97F4A7C15)
    z = rng_state[env]
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    z = z ^ (z >> np.uint64(31))
    return float(z >> np.uint64(11)) * (1.0 / 9007199254740992.0)


@numba.njit(cache=True)
def unflatten_padded(flat, offset, padded_shape, out):
    local = flat - offset
    plane = padded_shape[1] * padded_shape[2]
    out[0] = local // plane
    local -= out[0] * plane
    out[1] = local // padded_shape[2]
    out[2] = local - out[1] * padded_shape[2]


@numba.njit(cache=True, inline="always")
def write_direction(env, ndim, to_target_mm, vector_out):
    """The vector's first ndim + 1 entries: unit direction to the target and distance / 100 mm."""
    norm = 0.0
    for axis in range(ndim):
        norm += to_target_mm[axis] * to_target_mm[axis]
    norm = math.sqrt(norm)
    for axis in range(ndim):
        vector_out[env, axis] = to_target_mm[axis] / norm if norm > 0 else 0.0
    vector_out[env, ndim] = norm / 100.0


@numba.njit(cache=True)
def copy_patch(env, centre, pad, ndim, stride_i, stride_j, occupancy, clearance, goal_offset, patch_out):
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


@numba.njit(cache=True, inline="always")
def record_idle(env, reward_out, terminated_out, truncated_out, final_length):
    """The step of an environment whose episode has ended without auto-reset: it stays where it ended."""
    reward_out[env] = 0.0
    terminated_out[env] = False
    truncated_out[env] = False
    final_length[env] = 0


@numba.njit(cache=True, inline="always")
def record_step(env, reward, terminated, failed, max_steps, steps, episode_return, reward_out, terminated_out,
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


def seed_state(seed: int) -> np.uint64:
    # Mix the user's seed so that nearby seeds give unrelated streams.
    return np.uint64(np.random.SeedSequence(int(seed)).generate_state(1, np.uint64)[0])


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

    @property
    def patch_rows(self) -> np.ndarray:
        """The patch as the kernels take it, (N, 3, cells), a view of ``patch``: one compiled signature
        serves 2D and 3D maps (a 4D and a 5D patch compiled every kernel twice, seconds each)."""
        return np.reshape(self.patch, (self.patch.shape[0], 3, -1), copy=False)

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
                self.rng_state[env] = seed_state(seeds[env])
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
        self._restore_derived()
        self._observe_all()
        return self.observation()

    def _restore_derived(self) -> None:
        """Rebuild what the environments derive from their loaded state (nothing by default)."""

    def _observe_all(self) -> None:
        raise NotImplementedError

    def patch_keys(self) -> np.ndarray:
        """(N,) int64: environments with equal keys observe equal patches (a planner's rollouts
        share their encodings)."""
        raise NotImplementedError
