"""Every planner's waypoints become one kind of curve, measured one way (the paper's features).

Two conversions, the same for every planner:

* ``"corridor"`` (the default, :func:`corridor_trajectory`): the smoothest curve that stays within
  ``tolerance_mm`` of the planner's path and keeps the catheter's clearance. The path is resampled
  every ``step_mm``; a discrete smoothing spline (second differences, bending energy) with ends fixed
  at the entry and the target is fitted to it, and wherever the curve strays further than the
  tolerance or comes closer to an obstacle than the catheter radius, those samples are pinned
  harder to the path and the fit is solved again. A path that is itself too close to an obstacle
  comes back as its own polyline, and is measured (and flagged) as such. The tolerance defaults to
  one voxel: a cell path says where the catheter goes only to within a cell, so a curve within a
  cell of it is an equally true reading of it. Without this, a 1 mm staircase is measured as a
  staircase, and every grid planner's "maximum curvature" is that of a voxel corner.
* ``"interpolating"`` (:func:`curvilinear_trajectory`): an interpolating cubic spline through the
  waypoints, parameterised by chord length (natural end conditions), resampled every ``step_mm`` of
  arc length. It ignores the anatomy, so it can cut into the margin.

Metrics (:func:`trajectory_metrics`) on the resampled points:

* ``length_mm``: the polyline length;
* ``max_curvature_per_mm``: the largest discrete (Menger) curvature, the inverse radius of the
  circle through each three consecutive points: exact for points on a circle or a line;
* ``min_clearance_mm`` / ``mean_clearance_mm``: the grid's clearance map, interpolated linearly;
* ``smoothness_index`` = max curvature / kappa_max: <= 1 means kinematically feasible (for a rigid
  needle, kappa_max = 0, it is 0 for a straight path and infinite otherwise);
* ``max_curvature_rate_per_mm2``: the largest finite difference of the discrete curvature vector
  (Menger curvature along the binormal) between consecutive samples, per mm of arc: |dk/ds| of the
  curvature in a rotation-minimising frame, so both a change of curvature and a turn of the bending
  plane count. Against a rate bound the entry counts as a sample of zero curvature (the catheter
  leaves a straight guide);
* ``collision_free`` (clearance >= catheter radius everywhere) and ``feasible`` (that and the
  curvature within kappa_max, up to the rounding of exact arcs: :func:`curvature_within_limit`;
  for a device with a rate bound also the rate within it and no bend over the straight entry).

kappa_max defaults to 0.014 1/mm (a 71 mm minimum bend radius), the curvature limit of the
programmable bevel-tip steerable needle of the EDEN2020 project for which Segato et al.'s group
plans (the paper's catheter); set it to your device's limit.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy import ndimage
from scipy.interpolate import CubicSpline
from scipy.linalg import solveh_banded

from .anatomy.grid import LABELS, OccupancyGrid
from .anatomy.structures import NOGO_STRUCTURES, structure_trees
from .device import CURVATURE_ABSOLUTE_TOLERANCE_PER_MM, CURVATURE_RELATIVE_TOLERANCE, RATE_RELATIVE_TOLERANCE
from .errors import PlannerInputError
from .options import CONVERSIONS, DEFAULT_CONVERSION  # noqa: F401  (the conversions' names, re-exported)
from .space.polyline import arc_samples, deduplicate, resample_polyline
from .space.validity import clearance_along

DEFAULT_KAPPA_MAX_PER_MM = 0.014
DEFAULT_STEP_MM = 1.0
# A step below a hundredth of a millimetre only multiplies the samples (1e-9 mm asked for hundreds
# of GiB); above 10 mm the curvature of a bend is no longer resolved.
MIN_STEP_MM = 0.01
MAX_STEP_MM = 10.0
# A margin kept to within this (mm) is kept: the k-d tree distances' rounding, not anatomy.
MARGIN_TOLERANCE_MM = 1e-6
_DENSE_SAMPLES_PER_SEGMENT = 32
# Bending stiffness of the corridor fit as a length: wiggles shorter than this are smoothed away
# unless the corridor forbids it. Long against a cell, short against a 71 mm bend radius.
DEFAULT_SMOOTHING_LENGTH_MM = 20.0
_PIN_ITERATIONS = 40
_PIN_GROWTH = 4.0


def curvilinear_trajectory(waypoints_ras: np.ndarray, step_mm: float = DEFAULT_STEP_MM) -> np.ndarray:
    """Points (M, 3) every ``step_mm`` along the interpolating spline through the waypoints."""
    if not step_mm > 0:
        raise PlannerInputError(f"the trajectory step must be positive, got {step_mm} mm")
    points = deduplicate(np.asarray(waypoints_ras, dtype=float).reshape(-1, 3))
    if len(points) < 2:
        return points.copy()
    chord = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    spline = CubicSpline(chord, points, bc_type="natural")
    dense_parameter = np.concatenate([np.linspace(chord[i], chord[i + 1], _DENSE_SAMPLES_PER_SEGMENT, endpoint=False)
                                      for i in range(len(chord) - 1)] + [chord[-1:]])
    dense = spline(dense_parameter)
    arc, targets = arc_samples(dense, step_mm)
    return spline(np.interp(targets, arc, dense_parameter))


def smoothing_fit(paths: list[np.ndarray], weights: list[np.ndarray], stiffness: list[float]) -> list[np.ndarray]:
    """Per path, argmin_x sum_i w_i |x_i - p_i|^2 + s * sum_i |x_{i-1} - 2 x_i + x_{i+1}|^2, ends fixed.

    The normal equations of a path's interior samples are a symmetric positive-definite
    pentadiagonal system (diagonal w + s * [5, 6, ..., 6, 5], bands -4 and 1). The paths' systems
    are stacked block-diagonally (no band crosses from one path to the next) and solved in one
    O(total N) call, so ranking K candidate paths costs one solve per iteration, not K.
    """
    sizes = [len(path) - 2 for path in paths]
    total = sum(sizes)
    upper = np.zeros((3, total))                          # LAPACK upper banded storage
    rhs = np.empty((total, 3))
    row = 0
    for path, weight, s, interior in zip(paths, weights, stiffness, sizes):
        block = slice(row, row + interior)
        diagonal = np.full(interior, 6.0)
        diagonal[0] = diagonal[-1] = 5.0
        if interior == 1:
            diagonal[0] = 4.0
        upper[2, block] = weight[1:-1] + s * diagonal
        upper[1, row + 1:row + interior] = -4.0 * s
        upper[0, row + 2:row + interior] = s
        part = weight[1:-1, None] * path[1:-1]
        # The fixed ends enter the first two and last two equations.
        part[0] += 2.0 * s * path[0]
        part[-1] += 2.0 * s * path[-1]
        if interior > 1:
            part[1] -= s * path[0]
            part[-2] -= s * path[-1]
        rhs[block] = part
        row += interior
    solution = solveh_banded(upper, rhs)
    fitted, row = [], 0
    for path, interior in zip(paths, sizes):
        points = path.copy()
        points[1:-1] = solution[row:row + interior]
        fitted.append(points)
        row += interior
    return fitted


def corridor_trajectory(waypoints_ras: np.ndarray, grid: OccupancyGrid, step_mm: float = DEFAULT_STEP_MM,
                        tolerance_mm: float | None = None,
                        smoothing_length_mm: float = DEFAULT_SMOOTHING_LENGTH_MM) -> np.ndarray:
    """The smoothest curve within ``tolerance_mm`` of the path that keeps the catheter's clearance.

    Returns points (M, 3) about ``step_mm`` apart, from the first waypoint to the last. See the
    module docstring for the method; ``tolerance_mm`` defaults to the grid's largest spacing.
    """
    return corridor_trajectories([waypoints_ras], grid, step_mm, tolerance_mm, smoothing_length_mm)[0]


def corridor_trajectories(waypoints_list: list[np.ndarray], grid: OccupancyGrid, step_mm: float = DEFAULT_STEP_MM,
                          tolerance_mm: float | None = None,
                          smoothing_length_mm: float = DEFAULT_SMOOTHING_LENGTH_MM) -> list[np.ndarray]:
    """:func:`corridor_trajectory` of several paths at once (each path's result is the same)."""
    if not step_mm > 0:
        raise PlannerInputError(f"the trajectory step must be positive, got {step_mm} mm")
    if not smoothing_length_mm >= 0:
        raise PlannerInputError(f"the smoothing length must be >= 0, got {smoothing_length_mm} mm")
    tolerance = float(np.max(grid.spacing_mm)) if tolerance_mm is None else float(tolerance_mm)
    if not tolerance >= 0:
        raise PlannerInputError(f"the corridor tolerance must be >= 0, got {tolerance_mm} mm")
    paths = [resample_polyline(waypoints, step_mm) for waypoints in waypoints_list]
    results: list[np.ndarray | None] = list(paths)
    active = [i for i, path in enumerate(paths) if len(path) >= 3 and smoothing_length_mm > 0 and tolerance > 0]
    if not active:
        return results
    radius = grid.catheter_radius_mm
    spacing = {i: np.linalg.norm(np.diff(paths[i], axis=0), axis=1).mean() for i in active}
    # A second difference of samples h apart is h^2 x''; this stiffness makes the fit's cut-off
    # wavelength about smoothing_length_mm whatever the step.
    stiffness = {i: (smoothing_length_mm / spacing[i]) ** 4 for i in active}
    neighbourhood = {i: max(1, int(round(tolerance / spacing[i]))) for i in active}
    bounds = np.cumsum([0] + [len(paths[i]) for i in active])
    all_path_clearance = clearance_along(grid, np.vstack([paths[i] for i in active]))
    path_clearance = {i: all_path_clearance[bounds[k]:bounds[k + 1]] for k, i in enumerate(active)}
    weights = {i: np.ones(len(paths[i])) for i in active}
    for _ in range(_PIN_ITERATIONS):
        fitted = dict(zip(active, smoothing_fit([paths[i] for i in active], [weights[i] for i in active],
                                                 [stiffness[i] for i in active])))
        bounds = np.cumsum([0] + [len(paths[i]) for i in active])
        all_clearance = clearance_along(grid, np.vstack([fitted[i] for i in active]))
        still_active = []
        for k, i in enumerate(active):
            deviation = np.linalg.norm(fitted[i] - paths[i], axis=1)
            clearance = all_clearance[bounds[k]:bounds[k + 1]]
            # A sample is wrong if it leaves the corridor, or comes closer to an obstacle than the
            # catheter radius where the path itself did not.
            wrong = (deviation > tolerance + 1e-9) | (clearance < np.minimum(radius, path_clearance[i]) - 1e-6)
            if not wrong.any():
                results[i] = fitted[i]
                continue
            weights[i][ndimage.binary_dilation(wrong, iterations=neighbourhood[i])] *= _PIN_GROWTH
            still_active.append(i)
        active = still_active
        if not active:
            break
    return results       # paths still active after the last iteration stay their polylines


def _circle_terms(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """At each interior point, a x b and |a| |b| |c| of the triangle with its neighbours (a, b the
    chords to and from it, c the one across): the circle through the three has curvature
    2 |a x b| / (|a| |b| |c|), along the binormal a x b."""
    points = np.asarray(points, dtype=float)
    a = points[1:-1] - points[:-2]
    b = points[2:] - points[1:-1]
    c = points[2:] - points[:-2]
    return np.cross(a, b), np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1) * np.linalg.norm(c, axis=1)


def menger_curvature(points: np.ndarray) -> np.ndarray:
    """Curvature (1/mm) at each interior point: 1 / radius of the circle through it and its neighbours."""
    if len(np.asarray(points)) < 3:
        return np.zeros(0)
    cross, denominator = _circle_terms(points)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(denominator > 0, 2.0 * np.linalg.norm(cross, axis=1) / denominator, 0.0)


def curvature_vectors(points: np.ndarray) -> np.ndarray:
    """(M - 2, 3): at each interior point the Menger curvature (1/mm) along the binormal of the
    circle through it and its neighbours; its change along the curve is that of the curvature
    vector in a rotation-minimising frame (|dk/ds|^2 = kappa'^2 + kappa^2 tau^2)."""
    if len(np.asarray(points)) < 3:
        return np.zeros((0, 3))
    cross, denominator = _circle_terms(points)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(denominator[:, None] > 0, 2.0 * cross / denominator[:, None], 0.0)


def curvature_rates(points: np.ndarray, from_straight: bool) -> np.ndarray:
    """The curvature vector's change per mm between consecutive interior points (1/mm^2); with
    ``from_straight`` the entry counts as a point of zero curvature, so the first bend's rise counts."""
    points = np.asarray(points, dtype=float)
    vectors = curvature_vectors(points)
    if not len(vectors):
        return np.zeros(0)
    gaps = np.linalg.norm(np.diff(points, axis=0), axis=1)
    if from_straight:
        vectors = np.vstack([np.zeros((1, 3)), vectors])
        gaps = gaps[:len(vectors) - 1]
    else:
        gaps = gaps[1:len(vectors)]
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(gaps > 0, np.linalg.norm(np.diff(vectors, axis=0), axis=1) / gaps, 0.0)


@dataclass
class TrajectoryMetrics:
    length_mm: float
    max_curvature_per_mm: float
    min_clearance_mm: float
    mean_clearance_mm: float
    smoothness_index: float
    collision_free: bool
    feasible: bool
    kappa_max_per_mm: float
    step_mm: float
    point_count: int
    max_curvature_rate_per_mm2: float = 0.0
    curvature_rate_limit_per_mm2: float | None = None    # None: the device's curvature may jump
    straight_entry_mm: float = 0.0
    straight_entry_bend_per_mm: float = 0.0               # the largest curvature over the straight entry
    # How far the axis comes inside radius + margin of a no-go structure by exact distance to its
    # voxel centres (the clearance map is interpolated between them), and which structure.
    margin_shortfall_mm: float = 0.0
    margin_shortfall_structure: str | None = None

    def to_dict(self) -> dict:
        """The metrics as JSON-safe values (an infinite smoothness index, a rigid needle's bend, is None)."""
        values = asdict(self)
        return {key: (None if isinstance(value, float) and not np.isfinite(value) and key == "smoothness_index"
                      else value) for key, value in values.items()}

    @property
    def rate_within_limit(self) -> bool:
        limit = self.curvature_rate_limit_per_mm2
        return limit is None or bool(self.max_curvature_rate_per_mm2 <= limit * (1 + RATE_RELATIVE_TOLERANCE)
                                     + CURVATURE_ABSOLUTE_TOLERANCE_PER_MM)

    @property
    def straight_entry_kept(self) -> bool:
        return bool(self.straight_entry_bend_per_mm <= CURVATURE_ABSOLUTE_TOLERANCE_PER_MM)

    @property
    def margins_kept(self) -> bool:
        return bool(self.margin_shortfall_mm <= MARGIN_TOLERANCE_MM)

    @property
    def kept_but_margins(self) -> bool:
        """Whether the path keeps every constraint but (perhaps) a no-go margin by exact distance."""
        return bool(self.collision_free and curvature_within_limit(self.max_curvature_per_mm, self.kappa_max_per_mm)
                    and self.rate_within_limit and self.straight_entry_kept)

    @property
    def short_of_a_margin_only(self) -> bool:
        """Whether the path breaks no constraint but a no-go margin by exact distance."""
        return not self.margins_kept and self.kept_but_margins

    def constraint_failure(self, catheter_radius_mm: float) -> str:
        """Which feasibility constraint the trajectory breaks, in words; empty when feasible."""
        problems = []
        if not self.collision_free:
            problems.append(f"clearance {self.min_clearance_mm:.2f} mm < catheter radius {catheter_radius_mm:.2f} mm")
        if not curvature_within_limit(self.max_curvature_per_mm, self.kappa_max_per_mm):
            problems.append(f"curvature {self.max_curvature_per_mm:.4f} 1/mm > kappa_max "
                            f"{self.kappa_max_per_mm:g} 1/mm")
        if not self.rate_within_limit:
            problems.append(f"curvature rate {self.max_curvature_rate_per_mm2:.5f} 1/mm^2 > the device's bound "
                            f"{self.curvature_rate_limit_per_mm2:g} 1/mm^2 (its curvature cannot jump)")
        if not self.straight_entry_kept:
            problems.append(f"curvature {self.straight_entry_bend_per_mm:.4f} 1/mm within the straight entry's "
                            f"first {self.straight_entry_mm:g} mm")
        if not self.margins_kept:
            problems.append(f"{self.margin_shortfall_mm:.2f} mm inside the {self.margin_shortfall_structure}'s "
                            "margin by exact distance to its voxels")
        return "; ".join(problems)


def curvature_within_limit(curvature_per_mm: float, kappa_max_per_mm: float) -> bool:
    """Whether a measured curvature keeps the limit, up to the rounding of exact arcs' samples."""
    return bool(curvature_per_mm <= kappa_max_per_mm * (1 + CURVATURE_RELATIVE_TOLERANCE)
                + CURVATURE_ABSOLUTE_TOLERANCE_PER_MM)


def trajectory_metrics(points_ras: np.ndarray, grid: OccupancyGrid | None = None,
                       kappa_max_per_mm: float = DEFAULT_KAPPA_MAX_PER_MM, catheter_radius_mm: float | None = None,
                       step_mm: float = float("nan"), clearance_mm: np.ndarray | None = None,
                       rate_limit_per_mm2: float | None = None, straight_entry_mm: float = 0.0) -> TrajectoryMetrics:
    """Metrics of already-resampled trajectory points (clearance needs the grid; ``clearance_mm``
    is :func:`clearance_along` at the points, when the caller has it already; the rate limit and
    the straight entry are the device's, None and 0 for a device whose curvature may jump)."""
    if not kappa_max_per_mm >= 0:
        raise PlannerInputError(f"kappa_max must be >= 0, got {kappa_max_per_mm} 1/mm")
    points = np.asarray(points_ras, dtype=float).reshape(-1, 3)
    gaps = np.linalg.norm(np.diff(points, axis=0), axis=1)
    length = float(gaps.sum()) if len(points) > 1 else 0.0
    curvature = menger_curvature(points)
    max_curvature = float(curvature.max()) if len(curvature) else 0.0
    ramped = rate_limit_per_mm2 is not None or straight_entry_mm > 0
    rates = curvature_rates(points, from_straight=ramped)
    straight_bend = 0.0
    if straight_entry_mm > 0 and len(curvature):
        depth = np.concatenate([[0.0], np.cumsum(gaps)])
        # An interior point's curvature is that of its circle through its neighbours: it lies on the
        # straight entry when its next neighbour does.
        inside = depth[2:] <= straight_entry_mm + 1e-9
        straight_bend = float(curvature[inside].max()) if inside.any() else 0.0
    if grid is not None:
        clearance = clearance_along(grid, points) if clearance_mm is None else np.asarray(clearance_mm, float)
        radius = grid.catheter_radius_mm if catheter_radius_mm is None else catheter_radius_mm
        min_clearance, mean_clearance = float(clearance.min()), float(clearance.mean())
        collision_free = bool(min_clearance >= radius - 1e-6)
        shortfall, short_of = margin_shortfall_mm(grid, points) if collision_free else (0.0, None)
    else:
        min_clearance = mean_clearance = float("nan")
        collision_free = False
        shortfall, short_of = 0.0, None
    within = curvature_within_limit(max_curvature, kappa_max_per_mm)
    if kappa_max_per_mm > 0:
        smoothness = max_curvature / kappa_max_per_mm
    else:                # a rigid needle: any measurable bend is infinitely over its limit
        smoothness = 0.0 if within else float("inf")
    metrics = TrajectoryMetrics(length_mm=length, max_curvature_per_mm=max_curvature, min_clearance_mm=min_clearance,
                                mean_clearance_mm=mean_clearance, smoothness_index=float(smoothness),
                                collision_free=collision_free, feasible=False,
                                kappa_max_per_mm=float(kappa_max_per_mm), step_mm=float(step_mm),
                                point_count=len(points), max_curvature_rate_per_mm2=float(rates.max(initial=0.0)),
                                curvature_rate_limit_per_mm2=(None if rate_limit_per_mm2 is None
                                                              else float(rate_limit_per_mm2)),
                                straight_entry_mm=float(straight_entry_mm), straight_entry_bend_per_mm=straight_bend,
                                margin_shortfall_mm=round(float(shortfall), 4), margin_shortfall_structure=short_of)
    metrics.feasible = metrics.kept_but_margins and metrics.margins_kept
    return metrics


# The exact margin check reads the axis at most this far apart: by the distance's Lipschitz bound,
# a point between two samples is at most half of it nearer a structure than the nearer sample.
EXACT_SAMPLE_MM = 0.1


def margin_shortfall_mm(grid: OccupancyGrid, points_ras: np.ndarray) -> tuple[float, str | None]:
    """How far (mm) the axis through ``points_ras`` comes inside the catheter radius plus a no-go
    structure's margin, by exact distance to the structure's voxel centres (k-d trees, not the
    interpolated clearance map), and which structure: (0.0, None) when every margin is kept.

    The polyline is read every :data:`EXACT_SAMPLE_MM` at most and each distance lowered by half of
    that, so the answer holds along the whole polyline. Only samples the no-go map puts within a
    voxel diagonal of the threshold are looked up: the map, exact at voxel centres and 1-Lipschitz,
    is never off by more than that."""
    points = np.asarray(points_ras, float).reshape(-1, 3)
    if len(points) > 1:
        gaps = np.linalg.norm(np.diff(points, axis=0), axis=1)
        splits = np.maximum(1, np.ceil(gaps / EXACT_SAMPLE_MM).astype(np.int64))
        per_sample = np.repeat(splits, splits)
        fractions = (np.arange(per_sample.size) - np.repeat(np.cumsum(splits) - splits, splits)) / per_sample
        dense = np.vstack([np.repeat(points[:-1], splits, axis=0)
                           + np.repeat(points[1:] - points[:-1], splits, axis=0) * fractions[:, None], points[-1:]])
        half_gap = 0.5 * float((gaps / splits).max())
    else:
        dense, half_gap = points, 0.0
    radius = float(grid.catheter_radius_mm)
    diagonal = float(np.linalg.norm(grid.spacing_mm))
    near = dense[clearance_along(grid, dense, nogo=True) < radius + half_gap + diagonal]
    worst, name = 0.0, None
    if not len(near):
        return worst, name
    margins = grid.margins_mm
    for structure, tree in structure_trees(grid, NOGO_STRUCTURES).items():
        if tree is None:
            continue
        reach = radius + float(margins.get(structure, 0.0)) + half_gap
        distance = float(tree.query(near, k=1, distance_upper_bound=reach + 1e-6)[0].min())
        short = reach - distance
        if short > worst:
            worst, name = short, structure
    return worst, name


def check_step_mm(step_mm: float) -> None:
    """The trajectory sampling step every front end takes (``--step-mm``), checked once for all planners."""
    if not (np.isfinite(step_mm) and MIN_STEP_MM <= step_mm <= MAX_STEP_MM):
        raise PlannerInputError(f"the trajectory step must be in [{MIN_STEP_MM}, {MAX_STEP_MM}] mm, got {step_mm} mm")


def convert_paths(waypoints_list: list[np.ndarray], grid: OccupancyGrid, step_mm: float = DEFAULT_STEP_MM,
                  conversion: str = DEFAULT_CONVERSION) -> list[np.ndarray]:
    """The shared curvilinear conversion of planners' waypoints (see the module docstring); the
    corridor fits several paths in one batch."""
    check_step_mm(step_mm)
    if conversion == "corridor":
        return corridor_trajectories(waypoints_list, grid, step_mm)
    if conversion == "interpolating":
        return [curvilinear_trajectory(waypoints, step_mm) for waypoints in waypoints_list]
    raise PlannerInputError(f"the trajectory conversion must be one of {CONVERSIONS}, got {conversion!r}")


def convert_path(waypoints_ras: np.ndarray, grid: OccupancyGrid, step_mm: float = DEFAULT_STEP_MM,
                 conversion: str = DEFAULT_CONVERSION) -> np.ndarray:
    """:func:`convert_paths` of one path."""
    return convert_paths([waypoints_ras], grid, step_mm, conversion)[0]


def evaluate_paths(waypoints_list: list[np.ndarray], grid: OccupancyGrid, step_mm: float = DEFAULT_STEP_MM,
                   kappa_max_per_mm: float = DEFAULT_KAPPA_MAX_PER_MM,
                   conversion: str = DEFAULT_CONVERSION, rate_limit_per_mm2: float | None = None,
                   straight_entry_mm: float = 0.0) -> list[tuple[np.ndarray, TrajectoryMetrics]]:
    """The shared conversion and measurement of planners' waypoints (the clearance of all of them
    looked up in one batch)."""
    converted = convert_paths(waypoints_list, grid, step_mm, conversion)
    if not converted:
        return []
    bounds = np.cumsum([0] + [len(points) for points in converted])
    clearance = clearance_along(grid, np.vstack([np.asarray(points, float).reshape(-1, 3) for points in converted]))
    return [(points, trajectory_metrics(points, grid, kappa_max_per_mm, step_mm=step_mm,
                                        clearance_mm=clearance[bounds[i]:bounds[i + 1]],
                                        rate_limit_per_mm2=rate_limit_per_mm2, straight_entry_mm=straight_entry_mm))
            for i, points in enumerate(converted)]


def evaluate_path(waypoints_ras: np.ndarray, grid: OccupancyGrid, step_mm: float = DEFAULT_STEP_MM,
                  kappa_max_per_mm: float = DEFAULT_KAPPA_MAX_PER_MM,
                  conversion: str = DEFAULT_CONVERSION, rate_limit_per_mm2: float | None = None,
                  straight_entry_mm: float = 0.0) -> tuple[np.ndarray, TrajectoryMetrics]:
    """:func:`evaluate_paths` of one path."""
    return evaluate_paths([waypoints_ras], grid, step_mm, kappa_max_per_mm, conversion, rate_limit_per_mm2,
                          straight_entry_mm)[0]


# --------------------------------------------------------------------------------------------
# What a path passes
# --------------------------------------------------------------------------------------------
STRUCTURE_NAMES = {"vessels": "vessel", "cst": "CST", "outside_brain": "brain boundary"}
# The nearest structure is looked for within this distance of a sample (a path farther than this
# from every obstacle is far from all of them).
NEAREST_SEARCH_MM = 40.0


def clearance_profile(grid: OccupancyGrid, points_ras: np.ndarray) -> dict:
    """Along a trajectory: depth (mm of arc from the entry), clearance (mm, the interpolated map)
    and the nearest structure at each sample (``vessel``, ``CST``, ``brain boundary``, or ``none``
    when no obstacle lies within :data:`NEAREST_SEARCH_MM`)."""
    points = np.asarray(points_ras, float).reshape(-1, 3)
    if len(points) == 0 or not np.isfinite(points).all():
        raise PlannerInputError("a clearance profile needs a trajectory of finite points")
    depth = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    clearance = clearance_along(grid, points)
    # The grid's label map gives overlapping obstacles the same priority as STRUCTURE_NAMES' order.
    codes = {LABELS[name]: label for name, label in STRUCTURE_NAMES.items()}
    labels = grid.labels
    labels = np.where(np.isin(labels, list(codes)), labels, 0)
    axes = np.asarray(grid.index_to_ras, float)[:3, :grid.ndim]
    spacing = grid.spacing_mm
    index = grid.ras_to_index_points(points)
    nearest = []
    for point_index, value in zip(index, clearance):
        reach = min(NEAREST_SEARCH_MM, float(value) + 2.0 * float(spacing.max())) if np.isfinite(value) \
            else NEAREST_SEARCH_MM
        half = np.ceil(reach / spacing).astype(int)
        centre = np.rint(point_index).astype(int)
        lo = np.maximum(centre - half, 0)
        hi = np.minimum(centre + half + 1, grid.shape)
        window = labels[tuple(slice(a, b) for a, b in zip(lo, hi))]
        cells = np.argwhere(window > 0)
        if not len(cells):
            nearest.append("none")
            continue
        offsets = (cells + lo - point_index) @ axes.T
        closest = cells[int(np.argmin(np.einsum("ij,ij->i", offsets, offsets)))]
        nearest.append(codes[int(window[tuple(closest)])])
    return {"depth_mm": depth, "clearance_mm": clearance, "nearest": nearest,
            "catheter_radius_mm": float(grid.catheter_radius_mm)}


def profile_to_json(profile: dict, decimals: int = 3) -> dict:
    """A clearance profile with lists of rounded numbers (``plan --json``)."""
    return {"depth_mm": np.round(profile["depth_mm"], decimals).tolist(),
            "clearance_mm": [None if not np.isfinite(v) else round(float(v), decimals) for v in profile["clearance_mm"]],
            "nearest": list(profile["nearest"]), "catheter_radius_mm": profile["catheter_radius_mm"]}
