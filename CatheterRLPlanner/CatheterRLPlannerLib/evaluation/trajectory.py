"""Every planner's waypoints become one kind of curve, measured one way (the paper's features).

Conversion (:func:`curvilinear_trajectory`): an interpolating cubic spline through the waypoints,
parameterised by chord length (natural end conditions), resampled every ``step_mm`` of arc length.
The same conversion serves every planner, so none gets extra smoothing.

Metrics (:func:`trajectory_metrics`) on the resampled points:

* ``length_mm``: the polyline length;
* ``max_curvature_per_mm``: the largest discrete (Menger) curvature, the inverse radius of the
  circle through each three consecutive points: exact for points on a circle or a line;
* ``min_clearance_mm`` / ``mean_clearance_mm``: the grid's clearance map, interpolated linearly;
* ``smoothness_index`` = max curvature / kappa_max: <= 1 means kinematically feasible;
* ``collision_free`` (clearance >= catheter radius everywhere) and ``feasible`` (that and index <= 1).

kappa_max defaults to 0.014 1/mm (a 71 mm minimum bend radius), the curvature limit of the
programmable bevel-tip steerable needle of the EDEN2020 project for which Segato et al.'s group
plans (the paper's catheter); set it to your device's limit.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy import ndimage
from scipy.interpolate import CubicSpline

from ..anatomy.grid import OccupancyGrid
from ..errors import PlannerInputError

DEFAULT_KAPPA_MAX_PER_MM = 0.014
DEFAULT_STEP_MM = 1.0
_DENSE_SAMPLES_PER_SEGMENT = 32


def _deduplicate(points: np.ndarray) -> np.ndarray:
    keep = np.ones(len(points), dtype=bool)
    keep[1:] = np.linalg.norm(np.diff(points, axis=0), axis=1) > 1e-9
    return points[keep]


def curvilinear_trajectory(waypoints_ras: np.ndarray, step_mm: float = DEFAULT_STEP_MM) -> np.ndarray:
    """Points (M, 3) every ``step_mm`` along the interpolating spline through the waypoints."""
    if not step_mm > 0:
        raise PlannerInputError(f"the trajectory step must be positive, got {step_mm} mm")
    points = _deduplicate(np.asarray(waypoints_ras, dtype=float).reshape(-1, 3))
    if len(points) < 2:
        return points.copy()
    chord = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    spline = CubicSpline(chord, points, bc_type="natural")
    dense_parameter = np.concatenate([np.linspace(chord[i], chord[i + 1], _DENSE_SAMPLES_PER_SEGMENT, endpoint=False)
                                      for i in range(len(chord) - 1)] + [chord[-1:]])
    dense = spline(dense_parameter)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
    count = max(1, int(np.ceil(arc[-1] / step_mm - 1e-9)))
    targets = np.linspace(0.0, arc[-1], count + 1)
    return spline(np.interp(targets, arc, dense_parameter))


def menger_curvature(points: np.ndarray) -> np.ndarray:
    """Curvature (1/mm) at each interior point: 1 / radius of the circle through it and its neighbours."""
    points = np.asarray(points, dtype=float)
    if len(points) < 3:
        return np.zeros(0)
    a = points[1:-1] - points[:-2]
    b = points[2:] - points[1:-1]
    c = points[2:] - points[:-2]
    cross = np.linalg.norm(np.cross(a, b), axis=1)
    denominator = np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1) * np.linalg.norm(c, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        curvature = np.where(denominator > 0, 2.0 * cross / denominator, 0.0)
    return curvature


def clearance_along(grid: OccupancyGrid, points_ras: np.ndarray) -> np.ndarray:
    """Clearance (mm) at RAS points, linearly interpolated; 0 outside the grid."""
    index = grid.ras_to_index_points(points_ras)
    values = ndimage.map_coordinates(grid.clearance_mm, index.T, order=1, mode="nearest")
    outside = ~grid.contains_index(index)
    values[outside] = 0.0
    return values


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

    def to_dict(self) -> dict:
        return asdict(self)


def trajectory_metrics(points_ras: np.ndarray, grid: OccupancyGrid | None = None,
                       kappa_max_per_mm: float = DEFAULT_KAPPA_MAX_PER_MM, catheter_radius_mm: float | None = None,
                       step_mm: float = float("nan")) -> TrajectoryMetrics:
    """Metrics of already-resampled trajectory points (clearance needs the grid)."""
    if not kappa_max_per_mm > 0:
        raise PlannerInputError(f"kappa_max must be positive, got {kappa_max_per_mm} 1/mm")
    points = np.asarray(points_ras, dtype=float).reshape(-1, 3)
    length = float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum()) if len(points) > 1 else 0.0
    curvature = menger_curvature(points)
    max_curvature = float(curvature.max()) if len(curvature) else 0.0
    if grid is not None:
        clearance = clearance_along(grid, points)
        radius = grid.catheter_radius_mm if catheter_radius_mm is None else catheter_radius_mm
        min_clearance, mean_clearance = float(clearance.min()), float(clearance.mean())
        collision_free = bool(min_clearance >= radius - 1e-6)
    else:
        min_clearance = mean_clearance = float("nan")
        collision_free = False
    smoothness = max_curvature / kappa_max_per_mm
    return TrajectoryMetrics(length_mm=length, max_curvature_per_mm=max_curvature, min_clearance_mm=min_clearance,
                             mean_clearance_mm=mean_clearance, smoothness_index=float(smoothness),
                             collision_free=collision_free, feasible=bool(collision_free and smoothness <= 1.0),
                             kappa_max_per_mm=float(kappa_max_per_mm), step_mm=float(step_mm),
                             point_count=len(points))


def evaluate_path(waypoints_ras: np.ndarray, grid: OccupancyGrid, step_mm: float = DEFAULT_STEP_MM,
                  kappa_max_per_mm: float = DEFAULT_KAPPA_MAX_PER_MM) -> tuple[np.ndarray, TrajectoryMetrics]:
    """The shared conversion and measurement of one planner's waypoints."""
    points = curvilinear_trajectory(waypoints_ras, step_mm)
    return points, trajectory_metrics(points, grid, kappa_max_per_mm, step_mm=step_mm)
