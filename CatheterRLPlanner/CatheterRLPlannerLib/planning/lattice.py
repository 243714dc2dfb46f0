"""``lattice``: a resolution-complete search over tip positions and headings with arcs of bounded curvature.

In the spirit of Fu, Salzman and Alterovitz's RCS / RCS* steerable-needle planners (RSS 2021,
ICRA 2022), written here from their papers' idea:

* a search node is a continuous tip state (position and heading in the grid's mm frame) with its
  path length; a child follows one **primitive**: a piece of ``primitive_mm`` of arc length that
  goes straight or bends at each curvature level of ``kappa_levels`` x kappa_max towards one of
  ``bends`` directions around the heading (2D: left or right). Positions and headings are never
  snapped, so every path is an exact chain of arcs: curvature <= kappa_max by construction;
* the **resolution** is a duplicate rule: a child whose (voxel, heading bin) was already reached by
  a path at most as long is dropped. Heading bins are ``heading_bins`` per quarter turn (3D: per
  cube face axis, 6 faces; default 32 in 2D, 8 in 3D, measured: :data:`DEFAULT_HEADING_BINS`);
* every expanded node tries the **goal connection**: the one arc from its state to the target,
  kept when within kappa_max and free. Nodes are expanded by length plus the straight distance to
  the target (an admissible bound), and the search stops when no open node can beat the best path
  found: the result is the shortest path of the lattice and its goal connections;
* the search starts from every heading bin's centre at the entry (within the device's entry cone,
  when it has one) and from the ``arcs`` planner's shortest curve, when it finds one: the lattice
  then returns that curve or a shorter one, never a longer one;
* it is the **oracle**: when the open list empties without a path, no path of this resolution
  exists (``UNREACHABLE``, ``stats["proven"]``); when the expansion, node or time budget runs out
  first, the answer is unknown (``TIMEOUT`` without a path).

Primitive validity is the feasibility rule of :mod:`..space.curves` at samples every ``step_mm``, the
samples returned as ``trajectory_ras`` and measured by the metrics.

For a device with a curvature rate bound the search's states also carry the curvature, and its
primitives ramp it (:mod:`.ramped_lattice`); the arcs planner's seed is then its ramped curve.
Where the arcs planner finds none, the search with jumping curvature runs first, on half the
budget: a curve whose curvature ramps is one of bounded curvature, so its proof that none exists
holds for the device too, and it comes far sooner than the larger search's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba
import numpy as np
from numba import types
from numba.typed import Dict

from ..anatomy.grid import OccupancyGrid
from ..prepared import PreparedGrids
from ..errors import PlannerInputError
from ..space.curves import (DEFAULT_CHECK_STEP_MM, PIECE_WIDTH, CurveChecker, connection_piece, curve_valid,
                            piece_heading, piece_point, point_valid_mm)
from ..space.ramps import RAMP_SUB_MM, straight_entry_cells_mm
from .arcs import ArcsPlanner, curve_result, profile_for
from .contract import SAFEST_LENGTH_RATIO, PlanningProblem, PlanResult, PlanStatus, Stopwatch
from .heap import heap_pop, heap_push, new_heap
from .lattice_keys import (EXHAUSTED, FOUND_OPTIMAL, OUT_OF_BUDGET, bend_direction, clock_s, final_outcome,
                           free_voxel, grown, heading_bin, over_budget)
from .ramped_lattice import ramped_chain, ramped_lattice_search, start_states

# Heading bins per quarter turn. Measured on the 140 leave-one-out pairs (10 s budget): in 2D, 8
# bins proved a pair unsolvable that GA3C solved through a narrow corridor, 32 and 64 both solved 68
# and proved 72; in 3D, 8 bins solved 119 and proved 9 infeasible, 12 and 16 solved the same 119 but
# proved only 1 (the larger state space spends the expansion budget first).
DEFAULT_HEADING_BINS = {2: 32, 3: 8}
# The safest objective's rungs: extra clearance from the no-go structures (mm) tried largest first.
SAFEST_RUNGS_MM = (2.0, 1.0, 0.5)
# The longest curve a search under a rate bound integrates (mm): its buffers are sized for it.
MAX_RAMPED_LENGTH_MM = 1000.0




@numba.njit(cache=True)
def lattice_search(free, clearance, spacing, radius, certify, step, goal, start_positions, start_headings, start_costs,
                   kappa_max, kappas, bends, primitive, planar, bins, max_length, max_expansions, max_nodes,
                   time_budget_s, incumbent_cost):
    """The search of the module docstring. Start node i is (start_positions[i], start_headings[i]) at
    length start_costs[i] (already checked); primitives bend at each of ``kappas`` or go straight;
    goal connections bend up to ``kappa_max``. Returns (outcome, best cost, best node, its connection
    piece, parents, bend index, curvature index (len(kappas): straight), positions, headings,
    expansions, nodes)."""
    capacity = min(max_nodes, max(1024, 2 * start_positions.shape[0]))
    position = np.zeros((capacity, 3))
    heading = np.zeros((capacity, 3))
    cost = np.zeros(capacity)
    parent = np.full(capacity, -1, np.int64)
    bend_of = np.full(capacity, -1, np.int32)
    kappa_of = np.full(capacity, -1, np.int32)
    best_at = Dict.empty(key_type=types.int64, value_type=types.float64)
    keys, secondary, items, size = new_heap()
    nodes = 0
    started = clock_s()
    for i in range(start_positions.shape[0]):
        if nodes >= max_nodes:
            break
        position[nodes] = start_positions[i]
        heading[nodes] = start_headings[i]
        cost[nodes] = start_costs[i]
        dx = goal - start_positions[i]
        keys, secondary, items, size = heap_push(keys, secondary, items, size,
                                                 start_costs[i] + math.sqrt(np.sum(dx * dx)), 0.0, nodes)
        nodes += 1
    best_cost = incumbent_cost
    best_node = -1
    best_piece = np.zeros(PIECE_WIDTH)
    candidate = np.zeros((1, PIECE_WIDTH))
    child = np.zeros((1, PIECE_WIDTH))
    bend = np.zeros(3)
    expansions = 0
    outcome = EXHAUSTED
    truncated = nodes < start_positions.shape[0]
    while size > 0:
        node, size = heap_pop(keys, secondary, items, size)
        g = cost[node]
        d = goal - position[node]
        if g + math.sqrt(np.sum(d * d)) >= best_cost - 1e-9:
            outcome = FOUND_OPTIMAL if best_node >= 0 or incumbent_cost < np.inf else EXHAUSTED
            size = np.int64(0)
            break
        if over_budget(expansions, max_expansions, started, time_budget_s):
            outcome = OUT_OF_BUDGET
            break
        expansions += 1
        # The goal connection: the one arc from this state to the target.
        if connection_piece(position[node], heading[node], goal, kappa_max, candidate[0]):
            total = g + candidate[0, 10]
            if total < best_cost - 1e-9 and total <= max_length and curve_valid(free, clearance, spacing, radius,
                                                                                 certify, candidate, 1, step):
                best_cost = total
                best_node = node
                best_piece[:] = candidate[0]
        if g + primitive > max_length:
            continue
        for level in range(kappas.shape[0] + 1):
            kappa = 0.0 if level == kappas.shape[0] else kappas[level]
            count = 1 if kappa == 0.0 else bends
            for b in range(count):
                if nodes >= max_nodes:
                    truncated = True      # a child was dropped: an empty open list proves nothing
                    break
                if nodes >= capacity:
                    capacity = min(max_nodes, 2 * capacity)
                    position = grown(position, capacity)
                    heading = grown(heading, capacity)
                    cost = grown(cost, capacity)
                    parent = grown(parent, capacity)
                    bend_of = grown(bend_of, capacity)
                    kappa_of = grown(kappa_of, capacity)
                if kappa == 0.0:
                    bend[:] = 0.0
                else:
                    bend_direction(heading[node], b, bends, planar, bend)
                for a in range(3):
                    child[0, a] = position[node, a]
                    child[0, 3 + a] = heading[node, a]
                    child[0, 6 + a] = bend[a]
                child[0, 9] = kappa
                child[0, 10] = primitive
                # The child's state: the end of the piece, by the formulas its samples are checked with.
                piece_point(child[0], primitive, position[nodes])
                piece_heading(child[0], primitive, heading[nodes])
                norm = math.sqrt(heading[nodes, 0] ** 2 + heading[nodes, 1] ** 2 + heading[nodes, 2] ** 2)
                for a in range(3):
                    heading[nodes, a] /= norm
                g_child = g + primitive
                d = goal - position[nodes]
                if g_child + math.sqrt(np.sum(d * d)) >= best_cost - 1e-9:
                    continue
                voxel = free_voxel(position[nodes], spacing, free)
                if voxel < 0:
                    continue
                key = voxel * (6 * bins * bins) + heading_bin(heading[nodes], bins, planar)
                known = best_at.get(key, np.inf)
                if g_child >= known - 1e-9:
                    continue
                if not curve_valid(free, clearance, spacing, radius, certify, child, np.int64(1), step):
                    continue
                best_at[key] = g_child
                cost[nodes] = g_child
                parent[nodes] = node
                bend_of[nodes] = b if kappa > 0.0 else -1
                kappa_of[nodes] = level
                keys, secondary, items, size = heap_push(keys, secondary, items, size,
                                                         g_child + math.sqrt(np.sum(d * d)), -g_child, nodes)
                nodes += 1
    outcome = final_outcome(outcome, best_node, incumbent_cost, truncated)
    return (outcome, best_cost, best_node, best_piece, parent[:nodes].copy(), bend_of[:nodes].copy(),
            kappa_of[:nodes].copy(), position[:nodes].copy(), heading[:nodes].copy(), expansions, nodes)


def start_headings(ndim: int, bins: int) -> np.ndarray:
    """Unit headings at the centres of every heading bin (2D: in the map's plane)."""
    if ndim == 2:
        angles = -np.pi + (np.arange(4 * bins) + 0.5) * 2 * np.pi / (4 * bins)
        return np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], axis=1)
    centres = np.tan(-0.25 * np.pi + (np.arange(bins) + 0.5) * 0.5 * np.pi / bins)
    x, y = np.meshgrid(centres, centres, indexing="ij")
    headings = []
    for axis in range(3):
        for sign in (1.0, -1.0):
            h = np.zeros((bins * bins, 3))
            h[:, axis] = sign
            h[:, (axis + 1) % 3] = x.ravel()
            h[:, (axis + 2) % 3] = y.ravel()
            headings.append(h / np.linalg.norm(h, axis=1, keepdims=True))
    return np.concatenate(headings)


@dataclass
class LatticePlanner:
    """The resolution-complete lattice search and feasibility oracle (see the module docstring).

    Options: ``primitive_mm`` (arc length of a primitive), ``kappa_levels`` (fractions of kappa_max),
    ``bends`` (3D bending directions), ``heading_bins`` (per quarter turn), ``max_expansions``,
    ``max_nodes``, ``budget_s`` (default time budget when the problem has none), ``seed_with_arcs``
    (start from the ``arcs`` planner's curve), ``step_mm``.
    """

    primitive_mm: float = 6.0
    kappa_levels: tuple = (1.0, 0.5)
    bends: int = 8
    heading_bins: int | None = None          # per quarter turn; None: DEFAULT_HEADING_BINS of the dimension
    max_length_ratio: float | None = 1.5
    max_expansions: int = 400_000
    max_nodes: int = 4_000_000
    budget_s: float = 2.0
    seed_with_arcs: bool = True
    step_mm: float = DEFAULT_CHECK_STEP_MM
    name: str = "lattice"
    prepared: PreparedGrids = field(default_factory=PreparedGrids, init=False, repr=False, compare=False)
    _arcs: ArcsPlanner = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not (np.isfinite(self.primitive_mm) and 0.5 <= self.primitive_mm <= 50):
            raise PlannerInputError(f"lattice: primitive_mm must be in [0.5, 50] mm, got {self.primitive_mm}")
        levels = np.asarray(self.kappa_levels, float)
        if levels.ndim != 1 or not len(levels) or not np.all((levels > 0) & (levels <= 1)):
            raise PlannerInputError(f"lattice: kappa_levels must be fractions in (0, 1], got {self.kappa_levels!r}")
        for option, low, high in (("bends", 1, 64), ("heading_bins", 1, 64), ("max_expansions", 1, 10 ** 9),
                                  ("max_nodes", 1, 10 ** 8)):
            value = getattr(self, option)
            if option == "heading_bins" and value is None:
                continue
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not low <= value <= high:
                raise PlannerInputError(f"lattice: {option} must be an integer in [{low}, {high}], got {value!r}")
        if self.max_length_ratio is not None and not (np.isfinite(self.max_length_ratio)
                                                      and self.max_length_ratio >= 1):
            raise PlannerInputError(f"lattice: max_length_ratio must be >= 1 (or None), got {self.max_length_ratio}")
        if not (np.isfinite(self.budget_s) and self.budget_s > 0):
            raise PlannerInputError(f"lattice: budget_s must be positive, got {self.budget_s}")
        self._arcs = ArcsPlanner(step_mm=self.step_mm)

    def prepare(self, grid: OccupancyGrid) -> None:
        """The grid's arrays for the compiled checks, once per grid: on a grid with no-go margins also
        the safest objective's rung maps (the default objective), so no plan builds them."""
        self.prepared.get(grid, self._build)

    def _build(self, grid: OccupancyGrid) -> CurveChecker:
        checker = CurveChecker(grid, self.step_mm)
        if any(value > 0 for value in grid.margins_mm.values()):
            for extra in SAFEST_RUNGS_MM:
                checker.raised(extra)
        return checker

    def solve(self, problem: PlanningProblem) -> PlanResult:
        """The lattice's shortest feasible path (under the ``safest`` objective, then the safest rung's,
        see :meth:`_safest`); UNREACHABLE when the search proves there is none at its resolution;
        TIMEOUT when the budget ran out first."""
        problem.validate()
        grid = problem.grid
        checker = self.prepared.get(grid, self._build)
        clock = Stopwatch()
        device = problem.resolved_device
        planar = grid.ndim == 2
        bins = int(self.heading_bins if self.heading_bins is not None else DEFAULT_HEADING_BINS[grid.ndim])
        entry = checker.cell_to_mm(problem.start_cell)
        goal = checker.cell_to_mm(problem.goal_cell)
        budget_s = problem.budget_s if problem.budget_s is not None else self.budget_s
        max_length = device.max_length_mm if device.max_length_mm is not None else np.inf
        if self.max_length_ratio is not None:
            max_length = min(max_length, self.max_length_ratio * float(np.linalg.norm(goal - entry)))
        stats: dict = {"kappa_max_per_mm": device.kappa_max_per_mm, "primitive_mm": self.primitive_mm,
                       "heading_bins": bins, "bends": 2 if planar else self.bends, "objective": problem.objective}
        outcome, pieces, improved, expansions, profile = self._search(problem, checker, max_length, budget_s, clock,
                                                                       stats)
        stats.update(expansions=int(expansions), search_s=clock.elapsed_s,
                     proven_shortest=bool(outcome == FOUND_OPTIMAL))
        if pieces is not None:
            if problem.safest:
                pieces, profile = self._safest(problem, checker, pieces, profile, max_length, budget_s, clock, stats)
            return curve_result(self.name, checker, pieces, clock, stats, {"improved_on_arcs": improved},
                                profile=profile)
        if outcome == OUT_OF_BUDGET:
            return PlanResult.failure(self.name, grid, PlanStatus.TIMEOUT,
                                      f"the lattice search ran out of its budget ({expansions} expansions, "
                                      f"{clock.elapsed_s:.2f} s) before finding a path or proving there is none",
                                      clock.elapsed_s, stats)
        stats["proven"] = True
        length_rule = ("paths of any length" if self.max_length_ratio is None
                       else f"paths up to {self.max_length_ratio:g} times the straight distance")
        ramps = (" (so neither does one whose curvature ramps at the device's rate)" if device.ramped else "")
        return PlanResult.failure(self.name, grid, PlanStatus.UNREACHABLE,
                                  f"no curve within the device's curvature limit keeps the clearance from the entry to "
                                  f"the target{ramps} (proven at the lattice's resolution: {self.primitive_mm:g} mm "
                                  f"arcs, {bins} heading bins per quarter turn, {length_rule})", clock.elapsed_s, stats)

    def _search(self, problem: PlanningProblem, checker: CurveChecker, max_length: float, budget_s: float,
                clock: Stopwatch, stats: dict, record: bool = True, seed_with_arcs: bool | None = None):
        """One lattice search on ``checker``'s map: (outcome, pieces or None, improved on arcs, expansions)."""
        device = problem.resolved_device
        kappa_max = device.kappa_max_per_mm
        planar = checker.ndim == 2
        bins = int(self.heading_bins if self.heading_bins is not None else DEFAULT_HEADING_BINS[checker.ndim])
        entry = checker.cell_to_mm(problem.start_cell)
        goal = checker.cell_to_mm(problem.goal_cell)
        # The arcs planner's curve is an upper bound the search must beat (and the path if it cannot).
        seed = seed_profile = None
        if self.seed_with_arcs if seed_with_arcs is None else seed_with_arcs:
            seed, facts, source = self._arcs.shortest(problem, checker)
            seed_profile = profile_for(problem, checker, source)
            if record:
                stats["arcs"] = facts
        incumbent = float(seed[:, 10].sum()) if seed is not None else np.inf
        if record:
            stats["seed_length_mm"] = incumbent if seed is not None else None
        headings = start_headings(checker.ndim, bins)
        if device.max_entry_angle_deg is not None:
            normal = checker.inward_normal_mm(problem.start_cell)
            if normal is not None:
                headings = headings[headings @ normal >= np.cos(np.radians(device.max_entry_angle_deg)) - 1e-12]
        kappas = np.asarray(self.kappa_levels, float) * kappa_max if kappa_max > 0 else np.zeros(0)
        remaining = max(1e-3, budget_s - clock.elapsed_s)
        if device.ramped:
            if seed is None:
                # A curve whose curvature ramps is a curve of bounded curvature: where the search with
                # jumps proves there is none, there is no ramped one either (at its resolution), and
                # that proof takes a fraction of the search with curvature states.
                found = self._jumping_search(checker, entry, goal, headings, kappa_max, kappas, bins, max_length,
                                             0.5 * remaining, np.inf)
                if found[0] == EXHAUSTED:
                    if record:
                        stats["proven_by"] = "the search without curvature states"
                    return EXHAUSTED, None, False, found[9], None
                remaining = max(1e-3, budget_s - clock.elapsed_s)
            return self._ramped_search(problem, checker, entry, goal, headings, kappas, bins, max_length, remaining,
                                       seed, seed_profile, incumbent, stats, record)
        outcome, best_cost, best_node, best_piece, parents, bend_of, kappa_of, positions, node_headings, expansions, \
            nodes = self._jumping_search(checker, entry, goal, headings, kappa_max, kappas, bins, max_length, remaining,
                                         incumbent)
        if record:
            stats["nodes"] = int(nodes)
        if best_node >= 0:
            return outcome, self._chain(best_node, best_piece, parents, bend_of, kappa_of, positions, node_headings,
                                        kappas, planar), seed is not None, expansions, None
        return outcome, seed, False, expansions, None

    def _jumping_search(self, checker: CurveChecker, entry, goal, headings, kappa_max: float, kappas, bins: int,
                        max_length: float, remaining_s: float, incumbent: float):
        """The kernel's search with curvature that may jump (:func:`lattice_search`'s outputs)."""
        planar = checker.ndim == 2
        return lattice_search(checker.free, checker.clearance, checker.spacing, checker.radius_mm, checker.certify,
                              checker.step_mm, goal, entry[None, :].repeat(len(headings), 0), headings,
                              np.zeros(len(headings)), float(kappa_max), kappas,
                              int(2 if planar else self.bends), float(self.primitive_mm), planar, bins,
                              float(max_length), int(self.max_expansions), int(self.max_nodes), float(remaining_s),
                              incumbent)

    def _ramped_search(self, problem: PlanningProblem, checker: CurveChecker, entry, goal, headings, kappas, bins: int,
                       max_length: float, remaining_s: float, seed, seed_profile, incumbent: float, stats: dict,
                       record: bool):
        """:meth:`_search` for a device with a rate bound: the search whose states carry the curvature
        (:mod:`.ramped_lattice`), from the end of the straight entry at each start heading."""
        device = problem.resolved_device
        planar = checker.ndim == 2
        straight = straight_entry_cells_mm(device)
        if straight > 0:           # headings whose straight run leaves the free space are left out
            runs = np.zeros((len(headings), 1, PIECE_WIDTH))
            runs[:, 0, :3], runs[:, 0, 3:6], runs[:, 0, 10] = entry, headings, straight
            headings = headings[checker.valid_each(runs, np.ones(len(headings), np.int64))]
        starts = start_states(entry, headings, straight, planar)
        bends = int(2 if planar else self.bends)
        rate = float(device.rate_per_mm2)
        outcome, _, best_node, knots, count, parents, aims, states, curvatures, depths, expansions, nodes =             ramped_lattice_search(checker.free, checker.clearance, checker.spacing, checker.radius_mm,
                                  checker.certify, checker.step_mm, goal, starts, float(straight),
                                  float(device.kappa_max_per_mm), kappas, bends, float(self.primitive_mm), planar, bins,
                                  float(min(max_length, MAX_RAMPED_LENGTH_MM)), int(self.max_expansions),
                                  int(self.max_nodes), float(remaining_s), incumbent, rate, RAMP_SUB_MM)
        if record:
            stats["nodes"] = int(nodes)
        if best_node < 0:
            return outcome, seed, False, expansions, seed_profile
        pieces, profile_knots, root = ramped_chain(best_node, knots[:count], parents, aims, states, curvatures, depths,
                                                   kappas, bends, planar, rate, float(self.primitive_mm), RAMP_SUB_MM)
        if straight > 0:           # the run is straight: the frame at its end is the entry's
            run = np.zeros((1, PIECE_WIDTH))
            run[0, :3], run[0, 3:6], run[0, 10] = entry, root[3:6], straight
            pieces = np.vstack([run, pieces])
            profile_knots = np.vstack([[[0.0, 0.0, 0.0]], profile_knots])
        profile = {"depth_mm": profile_knots[:, 0], "k1_per_mm": profile_knots[:, 1], "k2_per_mm": profile_knots[:, 2],
                   "u_mm": root[6:9].copy(), "v_mm": root[9:12].copy()}
        return outcome, pieces, seed is not None, expansions, profile

    def _safest(self, problem: PlanningProblem, checker: CurveChecker, shortest: np.ndarray, profile: dict | None,
                max_length: float, budget_s: float, clock: Stopwatch, stats: dict) -> tuple[np.ndarray, dict | None]:
        """The safest objective on the lattice: the shortest path that keeps the largest rung of
        :data:`SAFEST_RUNGS_MM` more clearance from the no-go structures, among paths at most
        SAFEST_LENGTH_RATIO times as long as the shortest; the shortest when no rung has one. With the
        path, its curvature profile (``profile``, the shortest's; None for a G1 chain)."""
        budget = min(max_length, SAFEST_LENGTH_RATIO * float(shortest[:, 10].sum()) * (1 + 1e-9))
        stats["safest_extra_mm"] = 0.0
        # The rungs' searches may take twice what the shortest search took, in all: an anytime
        # improvement, about three times the shortest objective's time (docs/anatomy.md, "The
        # safest objective"). Only search time counts, so a rung map built on a grid's first plan,
        # or a first call's compilation, does not change which path a plan returns.
        search_budget_s = min(2.0 * clock.elapsed_s, max(0.0, budget_s - clock.elapsed_s))
        # The shortest path itself keeps some extra clearance: it is the shortest path of every rung
        # up to that, and those rungs need no search.
        kept = checker.nogo_min_mean_each(shortest[None], np.array([len(shortest)]))[0, 0] - checker.radius_mm
        for extra in SAFEST_RUNGS_MM:
            if kept >= extra:
                stats["safest_extra_mm"] = extra
                return shortest, profile
            raised = checker.raised(extra)
            ends = [raised.cell_to_mm(cell) for cell in (problem.start_cell, problem.goal_cell)]
            if not all(point_valid_mm(raised.free, raised.clearance, raised.spacing, raised.radius_mm, *point)
                       for point in ends):
                continue
            if search_budget_s <= 0:
                break
            # Unseeded: the rung's whole cost is its search, which stops at the budget.
            started = clock.elapsed_s
            _, pieces, _, _, rung_profile = self._search(problem, raised, budget, started + search_budget_s, clock,
                                                         stats, record=False, seed_with_arcs=False)
            search_budget_s -= clock.elapsed_s - started
            if pieces is not None and checker.valid(pieces):
                stats["safest_extra_mm"] = extra
                return pieces, rung_profile
        return shortest, profile

    def _chain(self, node, last_piece, parents, bend_of, kappa_of, positions, headings, kappas, planar) -> np.ndarray:
        """The pieces from the entry to ``node``, then its goal connection."""
        lineage = []
        while node >= 0:
            lineage.append(node)
            node = int(parents[node])
        lineage.reverse()
        pieces = []
        bend = np.zeros(3)
        levels_count = len(kappas)
        for child in lineage[1:]:
            origin = int(parents[child])
            level = int(kappa_of[child])
            kappa = 0.0 if level == levels_count else float(kappas[level])
            if kappa > 0:
                bend_direction(headings[origin], int(bend_of[child]), 2 if planar else self.bends, planar, bend)
            else:
                bend[:] = 0.0
            pieces.append(np.concatenate([positions[origin], headings[origin], bend, [kappa, self.primitive_mm]]))
        pieces.append(np.asarray(last_piece, float))
        return np.asarray(pieces)

