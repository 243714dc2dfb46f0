"""``arcs``: closed-form curves of bounded curvature from the entry to the target, searched in one batch.

The candidates, all with curvature <= the device's kappa_max and a continuous heading:

* the straight line;
* **single arcs**: the arc leaving the entry at angle theta to the chord, in a bending plane psi
  around the chord, reaches the target with curvature 2 sin(theta) / |chord|; theta runs in
  ``heading_levels`` steps up to the limit's angle and psi over ``bend_planes`` planes (2D: both
  sides);
* **two-arc curves**: a first piece (an arc of kappa_max or kappa_max / 2 bending in one of
  ``first_bends`` directions, or a straight run) of a fraction of the chord's length from a start
  heading within ``two_arc_max_angle_deg`` of the chord, optionally a straight run, then the one arc
  that reaches the target from there (a C shape when it bends the same way, an S when it bends
  back), kept when that arc's curvature is within the limit.

Every candidate's length is known in closed form, so they are sorted shortest first and checked in
that order with the compiled feasibility rule (:mod:`..space.curves`) until one keeps the clearance:
the result is the shortest valid candidate. Under the ``safest`` objective (the default) the result
is the valid candidate at most ``SAFEST_LENGTH_RATIO`` times as long as that one whose smallest
clearance to the no-go structures is largest (to 0.1 mm; then its mean clearance). The entry heading
may be limited to the device's cone around the brain surface's inward normal, and the length to its
insertion limit. The returned curve is the exact chain of pieces, sampled every ``step_mm``
(``PlanResult.trajectory_ras``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..anatomy.grid import OccupancyGrid
from ..prepared import PreparedGrids
from ..errors import PlannerInputError
from ..space.curves import (DEFAULT_CHECK_STEP_MM, PIECE_WIDTH, CurveChecker, arcs_around_chord, connection_chains,
                            normal_frame, unit)
from ..space.ramps import RAMP_SUB_MM, profile_of, ramp_chains, ramp_width
from .contract import SAFEST_LENGTH_RATIO, PlanningProblem, PlanResult, PlanStatus, Stopwatch

# Minimum clearances closer than this (mm) are ties, broken by the mean clearance.
SAFEST_CLEARANCE_RESOLUTION_MM = 0.1
# Candidates are ramped for a rate-bounded device this many at a time, in the order of their lengths.
RAMP_BATCH = 512
# Ramping changes a candidate's length by less than this (mm; docs/benchmarks.md, "Curvature rate").
RAMP_LENGTH_SLACK_MM = 5.0


def safest_order(checker: CurveChecker, pieces: np.ndarray, counts: np.ndarray, lengths: np.ndarray,
                 shortest_mm: float) -> np.ndarray:
    """Indices of the candidates at most SAFEST_LENGTH_RATIO x ``shortest_mm`` long whose samples keep
    the clearance, safest first (largest smallest no-go clearance to 0.1 mm, then largest mean)."""
    within = np.flatnonzero(lengths <= shortest_mm * SAFEST_LENGTH_RATIO * (1 + 1e-12))
    if not len(within):
        return within
    nogo = checker.nogo_min_mean_each(pieces[within], counts[within])
    keep = nogo[:, 0] >= 0.0
    within, nogo = within[keep], nogo[keep]
    key_min = np.floor(np.minimum(nogo[:, 0], 1e6) / SAFEST_CLEARANCE_RESOLUTION_MM)
    order = np.lexsort((-np.minimum(nogo[:, 1], 1e6), -key_min))
    return within[order]

SHAPES = ("straight", "arc", "two_arcs", "arc_straight_arc")


def _padded(arrays: list[np.ndarray]) -> np.ndarray:
    width = max(a.shape[1] for a in arrays)
    return np.concatenate([np.concatenate([a, np.zeros((len(a), width - a.shape[1], PIECE_WIDTH))], axis=1)
                           for a in arrays])


@dataclass
class CurveCandidates:
    """Candidate chains (N, C pieces max, PIECE_WIDTH), their piece counts, lengths and shape codes;
    for ramped candidates, also the G1 chain each was ramped from (``sources``)."""

    pieces: np.ndarray
    counts: np.ndarray
    lengths: np.ndarray
    shapes: np.ndarray
    sources: np.ndarray | None = None

    @classmethod
    def concatenate(cls, parts: list["CurveCandidates"]) -> "CurveCandidates":
        sources = None if any(p.sources is None for p in parts) else _padded([p.sources for p in parts])
        return cls(_padded([p.pieces for p in parts]), np.concatenate([p.counts for p in parts]),
                   np.concatenate([p.lengths for p in parts]), np.concatenate([p.shapes for p in parts]), sources)

    def keep(self, mask: np.ndarray) -> "CurveCandidates":
        """The candidates at a boolean mask or an index array, in its order."""
        return CurveCandidates(self.pieces[mask], self.counts[mask], self.lengths[mask], self.shapes[mask],
                               None if self.sources is None else self.sources[mask])

    def shortest_first(self) -> "CurveCandidates":
        return self.keep(np.argsort(self.lengths, kind="stable"))

    def source(self, index: int) -> np.ndarray | None:
        """The G1 chain candidate ``index`` was ramped from (its zero-length padding dropped)."""
        if self.sources is None:
            return None
        chain = self.sources[index]
        return chain[chain[:, 10] > 0]


def directions_around(axis: np.ndarray, angles: np.ndarray, azimuths: np.ndarray, planar: bool) -> np.ndarray:
    """(N, 3) unit directions, the n-th at ``angles[n]`` from ``axis`` towards azimuth ``azimuths[n]``
    around it. In 2D (``planar``) the azimuth only picks the side of the axis in the map's plane:
    its cosine's sign."""
    axis = unit(np.asarray(axis, float))
    angles = np.asarray(angles, float)
    azimuths = np.asarray(azimuths, float)
    if planar:
        u = np.array([-axis[1], axis[0], 0.0])
        sides = np.where(np.cos(azimuths) >= 0, 1.0, -1.0)
        return np.cos(angles)[:, None] * axis + (np.sin(angles) * sides)[:, None] * u
    u, v = normal_frame(axis[None, :])
    normal = np.cos(azimuths)[:, None] * u[0] + np.sin(azimuths)[:, None] * v[0]
    return np.cos(angles)[:, None] * axis + np.sin(angles)[:, None] * normal


def _around(axis: np.ndarray, angles: np.ndarray, planes: np.ndarray, planar: bool) -> np.ndarray:
    """Unit directions at ``angles`` from ``axis`` in ``planes`` around it (all combinations, angle
    major, flattened). In 2D the planes are the two sides of the axis in the map's plane."""
    angles = np.asarray(angles, float)
    planes = np.array([0.0, np.pi]) if planar else np.asarray(planes, float)
    return directions_around(axis, np.repeat(angles, len(planes)), np.tile(planes, len(angles)), planar)


def _bends_normal_to(headings: np.ndarray, count: int, planar: bool) -> np.ndarray:
    """(H, B, 3) unit bending directions normal to each heading: ``count`` around it (2D: both sides)."""
    if planar:
        u = np.stack([-headings[:, 1], headings[:, 0], np.zeros(len(headings))], axis=1)
        return np.stack([u, -u], axis=1)
    u, v = normal_frame(headings)
    angles = 2 * np.pi * np.arange(count) / count
    return np.cos(angles)[None, :, None] * u[:, None, :] + np.sin(angles)[None, :, None] * v[:, None, :]


def single_arc_candidates(entry_mm, target_mm, kappa_max: float, heading_levels: int, bend_planes: int,
                          planar: bool) -> CurveCandidates:
    """The straight line and the single arcs entry -> target with curvature <= ``kappa_max``: the arc
    leaving at each of ``heading_levels`` angles up to the limit's, in each of ``bend_planes``
    planes around the chord (2D: both sides), compiled (:func:`..space.curves.arcs_around_chord`)."""
    entry_mm, target_mm = np.asarray(entry_mm, float), np.asarray(target_mm, float)
    u, v = normal_frame(unit(target_mm - entry_mm)[None, :])
    pieces = arcs_around_chord(entry_mm, target_mm, float(kappa_max), int(heading_levels), int(bend_planes),
                               bool(planar), u[0], v[0])
    shapes = np.where(pieces[:, 9] > 0, SHAPES.index("arc"), SHAPES.index("straight"))
    return CurveCandidates(pieces[:, None, :], np.ones(len(pieces), np.int64), pieces[:, 10], shapes)


def two_arc_candidates(entry_mm, target_mm, kappa_max: float, start_levels: int, start_planes: int,
                       max_angle_rad: float, first_bends: int, fractions, straight_fractions,
                       planar: bool) -> CurveCandidates:
    """First piece (arc or straight), optional straight run, closing arc; all with curvature <= ``kappa_max``,
    from the entry at start headings within ``max_angle_rad`` of the chord."""
    chord = target_mm - entry_mm
    angles = max_angle_rad * np.arange(1, start_levels + 1) / start_levels
    planes = 2 * np.pi * np.arange(start_planes) / start_planes
    headings = np.concatenate([unit(chord)[None, :], _around(chord, angles, planes, planar)])   # (H, 3)
    return connection_candidates(np.broadcast_to(entry_mm, headings.shape), headings, target_mm, kappa_max,
                                 first_bends, fractions, straight_fractions, planar)[0]


def connection_candidates(starts_mm: np.ndarray, headings: np.ndarray, target_mm, kappa_max: float, first_bends: int,
                          fractions, straight_fractions, planar: bool) -> tuple[CurveCandidates, np.ndarray]:
    """Two- and three-piece curves from given states (starts (H, 3) at unit headings (H, 3)) to the target.

    A first piece (an arc of kappa_max or kappa_max / 2 in one of ``first_bends`` directions, or a
    straight run) of each ``fractions`` of the state's distance to the target, optionally a straight
    run (``straight_fractions`` of that distance), then the one arc that reaches the target, kept
    when it is within the limit. Returns the candidates and the index of each one's state.
    """
    starts_mm = np.ascontiguousarray(starts_mm, float)
    headings = np.ascontiguousarray(headings, float)
    bends = np.ascontiguousarray(_bends_normal_to(headings, first_bends, planar))            # (H, B, 3)
    kappas = np.array([kappa_max, 0.5 * kappa_max, 0.0])
    chains, counts, lengths, origins = connection_chains(
        starts_mm, headings, bends, kappas, np.asarray(fractions, float), np.asarray(straight_fractions, float),
        np.asarray(target_mm, float), float(kappa_max))
    shapes = np.where(counts == 3, SHAPES.index("arc_straight_arc"), SHAPES.index("two_arcs"))
    return CurveCandidates(chains, counts, lengths, shapes), origins


@dataclass
class ArcsPlanner:
    """Closed-form bounded-curvature curves, shortest first (see the module docstring).

    Options: ``heading_levels`` and ``bend_planes`` (the single arcs), ``single_arcs`` (False leaves
    them out, for a caller that has already checked them), ``two_arcs`` (also the two-arc and
    arc-straight-arc curves), their ``two_arc_levels``, ``two_arc_planes``,
    ``two_arc_max_angle_deg``, ``first_bends``, ``first_fractions`` and ``straight_fractions`` (of the
    chord's length), and ``step_mm`` (the check and output sampling).
    """

    heading_levels: int = 48
    bend_planes: int = 72
    single_arcs: bool = True
    two_arcs: bool = True
    two_arc_levels: int = 4
    two_arc_planes: int = 12
    two_arc_max_angle_deg: float = 40.0
    first_bends: int = 8
    first_fractions: tuple = (0.15, 0.3, 0.45, 0.6)
    straight_fractions: tuple = (0.0, 0.25)
    step_mm: float = DEFAULT_CHECK_STEP_MM
    name: str = "arcs"
    prepared: PreparedGrids = field(default_factory=PreparedGrids, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for option in ("heading_levels", "bend_planes", "two_arc_levels", "two_arc_planes", "first_bends"):
            value = getattr(self, option)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not 1 <= value <= 4096:
                raise PlannerInputError(f"arcs: {option} must be an integer in [1, 4096], got {value!r}")
        if not (self.single_arcs or self.two_arcs):
            raise PlannerInputError("arcs: single_arcs and two_arcs are both off, which leaves no candidate curve")
        if not (np.isfinite(self.step_mm) and 0.01 <= self.step_mm <= 1.0):
            raise PlannerInputError(f"arcs: step_mm must be in [0.01, 1] mm, got {self.step_mm}")
        if not 0 < self.two_arc_max_angle_deg < 90:
            raise PlannerInputError(f"arcs: two_arc_max_angle_deg must be in (0, 90), got {self.two_arc_max_angle_deg}")
        for option in ("first_fractions", "straight_fractions"):
            values = np.asarray(getattr(self, option), float)
            if values.ndim != 1 or not len(values) or not np.all((values >= 0) & (values < 1)):
                raise PlannerInputError(f"arcs: {option} must be fractions in [0, 1), got {getattr(self, option)!r}")

    def prepare(self, grid: OccupancyGrid) -> None:
        """The grid's arrays for the compiled checks, once per grid."""
        self.prepared.get(grid, self._build)

    def _build(self, grid: OccupancyGrid) -> CurveChecker:
        return CurveChecker(grid, self.step_mm)

    def candidates(self, problem: PlanningProblem, checker: CurveChecker) -> CurveCandidates:
        """Every candidate curve of the problem within the device's limits, shortest first."""
        device = problem.resolved_device
        entry = checker.cell_to_mm(problem.start_cell)
        target = checker.cell_to_mm(problem.goal_cell)
        planar = checker.ndim == 2
        kappa = device.kappa_max_per_mm
        parts = []
        if self.single_arcs:
            parts.append(single_arc_candidates(entry, target, kappa, self.heading_levels, self.bend_planes, planar))
        if self.two_arcs and kappa > 0:
            parts.append(two_arc_candidates(entry, target, kappa, self.two_arc_levels, self.two_arc_planes,
                                            np.radians(self.two_arc_max_angle_deg), self.first_bends,
                                            self.first_fractions, self.straight_fractions, planar))
        if not parts:   # two-arc curves only, for a straight device: there are none
            return CurveCandidates(np.zeros((0, 1, PIECE_WIDTH)), np.zeros(0, np.int64), np.zeros(0), np.zeros(0, np.int64))
        found = CurveCandidates.concatenate(parts)
        keep = np.ones(len(found.lengths), bool)
        if device.max_length_mm is not None:
            keep &= found.lengths <= device.max_length_mm
        if device.max_entry_angle_deg is not None:
            normal = checker.inward_normal_mm(problem.start_cell)
            if normal is not None:
                keep &= found.pieces[:, 0, 3:6] @ normal >= np.cos(np.radians(device.max_entry_angle_deg)) - 1e-12
        return found.keep(keep).shortest_first()

    def ramped(self, problem: PlanningProblem, checker: CurveChecker, found: CurveCandidates,
               safest: bool) -> CurveCandidates:
        """The candidates as curvature-continuous curves for the device's rate bound (:mod:`..space.ramps`),
        shortest first, those that cannot be ramped left out. They are ramped in batches in the order
        of their arcs' lengths, until the rest are too long to matter for the objective."""
        device = problem.resolved_device
        goal = checker.cell_to_mm(problem.goal_cell)
        planar = checker.ndim == 2
        width = ramp_width(found.counts, device.kappa_max_per_mm, device.rate_per_mm2, device.straight_entry_mm)
        parts, best = [], np.inf
        ratio = SAFEST_LENGTH_RATIO if safest else 1.0
        for begin in range(0, len(found.lengths), RAMP_BATCH):
            # Ramping lengthens or shortens a curve by a few mm at most: candidates whose arcs are longer
            # than that beyond the best ramped curve's (times the safest objective's ratio) cannot win.
            if found.lengths[begin] > best * ratio + RAMP_LENGTH_SLACK_MM:
                break
            batch = slice(begin, begin + RAMP_BATCH)
            pieces, counts, lengths = ramp_chains(found.pieces[batch], found.counts[batch], goal, device.rate_per_mm2,
                                                  float(device.straight_entry_mm), float(device.kappa_max_per_mm),
                                                  planar, RAMP_SUB_MM, width)
            keep = counts > 0
            if device.max_length_mm is not None:
                keep &= lengths <= device.max_length_mm
            if not keep.any():
                continue
            used = int(counts[keep].max())
            part = CurveCandidates(pieces[keep, :used], counts[keep], lengths[keep], found.shapes[batch][keep],
                                   found.pieces[batch][keep]).shortest_first()
            index = checker.first_valid(part.pieces, part.counts, np.arange(len(part.lengths)))
            if index >= 0:
                best = min(best, float(part.lengths[index]))
            parts.append(part)
        if not parts:
            return CurveCandidates(np.zeros((0, 1, PIECE_WIDTH)), np.zeros(0, np.int64), np.zeros(0), np.zeros(0, np.int64),
                                   np.zeros((0, 1, PIECE_WIDTH)))
        return CurveCandidates.concatenate(parts).shortest_first()

    def shortest(self, problem: PlanningProblem, checker: CurveChecker
                 ) -> tuple[np.ndarray | None, dict, np.ndarray | None]:
        """The shortest valid candidate (see :meth:`best`)."""
        return self.best(problem, checker, safest=False)

    def best(self, problem: PlanningProblem, checker: CurveChecker, safest: bool | None = None
             ) -> tuple[np.ndarray | None, dict, np.ndarray | None]:
        """The candidate of the problem's objective (``safest`` overrides it; see the module docstring):
        its pieces (None when no candidate is valid), facts about the search, and for a ramped
        candidate the G1 chain it was ramped from (else None)."""
        safest = problem.safest if safest is None else safest
        found = self.candidates(problem, checker)
        facts = {"candidates": int(len(found.lengths))}
        if problem.resolved_device.ramped and len(found.lengths):
            found = self.ramped(problem, checker, found, safest)
            facts["ramped_candidates"] = int(len(found.lengths))
        index = checker.first_valid(found.pieces, found.counts, np.arange(len(found.lengths))) if len(found.lengths) else -1
        if index < 0:
            return None, facts, None
        if safest:
            facts["shortest_length_mm"] = float(found.lengths[index])
            order = safest_order(checker, found.pieces, found.counts, found.lengths, float(found.lengths[index]))
            chosen = checker.first_valid(found.pieces, found.counts, order) if len(order) else -1
            index = chosen if chosen >= 0 else index
        facts.update(shape=SHAPES[int(found.shapes[index])], rank=int(index))
        return found.pieces[index, :found.counts[index]], facts, found.source(index)

    def solve(self, problem: PlanningProblem) -> PlanResult:
        """The shortest candidate curve that keeps the clearance, or NO_SOLUTION when none does."""
        problem.validate()
        grid = problem.grid
        checker = self.prepared.get(grid, self._build)
        clock = Stopwatch()
        pieces, facts, source = self.best(problem, checker)
        device = problem.resolved_device
        stats = {"kappa_max_per_mm": device.kappa_max_per_mm, "objective": problem.objective, **facts}
        if pieces is None:
            limits = "curvature and rate limits" if device.ramped else "curvature limit"
            return PlanResult.failure(self.name, grid, PlanStatus.NO_SOLUTION,
                                      f"no straight, single-arc or two-arc curve within the device's {limits} "
                                      "keeps the clearance", clock.elapsed_s, stats)
        return curve_result(self.name, checker, pieces, clock, stats, profile=profile_for(problem, checker, source))


def profile_for(problem: PlanningProblem, checker: CurveChecker, source: np.ndarray | None) -> dict | None:
    """The continuous curvature profile of a ramped curve from the G1 chain it was ramped from."""
    if source is None or not problem.resolved_device.ramped:
        return None
    return profile_of(source, checker.cell_to_mm(problem.goal_cell), problem.resolved_device, checker.ndim == 2)


def curve_result(name: str, checker: CurveChecker, pieces: np.ndarray, clock: Stopwatch, stats: dict,
                 extra: dict | None = None, profile: dict | None = None) -> PlanResult:
    """A success holding the exact chain: its junctions as waypoints, its samples as the trajectory;
    a ramped chain's continuous curvature ``profile`` (:func:`..space.ramps.profile_of`) goes into
    the stats with its frame in RAS, for the steering export."""
    samples = checker.samples_mm(pieces)
    junctions = np.vstack([pieces[:, :3], samples[-1:]])
    grid = checker.grid
    ndim = checker.ndim
    # The exact insertion heading: a steering export of a ramped curve starts from it (steering.py).
    ahead = checker.mm_to_ras(np.vstack([pieces[0, :3], pieces[0, :3] + pieces[0, 3:6]]))
    insertion = (ahead[1] - ahead[0]) / np.linalg.norm(ahead[1] - ahead[0])
    stats = {**stats, **(extra or {}), "length_mm": float(pieces[:, 10].sum()),
             "insertion_direction_ras": [float(v) for v in insertion],
             **({} if profile is None else {"curvature_profile": _profile_ras(checker, profile)}),
             "piece_kappa_per_mm": [float(k) for k in pieces[:, 9]],
             "piece_length_mm": [float(v) for v in pieces[:, 10]]}
    return PlanResult.from_waypoints(name, grid, junctions[:, :ndim] / checker.spacing[:ndim], clock.elapsed_s, stats,
                                     trajectory_ras=checker.mm_to_ras(samples))


def _profile_ras(checker: CurveChecker, profile: dict) -> dict:
    """A profile's knots as lists, its entry frame (u, v) as RAS directions."""
    def direction(vector_mm):
        ends = checker.mm_to_ras(np.vstack([np.zeros(3), vector_mm]))
        step = ends[1] - ends[0]
        if np.linalg.norm(step) == 0:      # a 2D map's v is its plane's normal, which the map's frame drops
            axes = checker.mm_to_ras(np.vstack([np.zeros(3), np.eye(3)[:2]]))
            step = np.cross(axes[1] - axes[0], axes[2] - axes[0])
        return [float(v) for v in step / np.linalg.norm(step)]

    return {"depth_mm": [float(v) for v in profile["depth_mm"]], "k1_per_mm": [float(v) for v in profile["k1_per_mm"]],
            "k2_per_mm": [float(v) for v in profile["k2_per_mm"]], "u_ras": direction(profile["u_mm"]),
            "v_ras": direction(profile["v_mm"])}
