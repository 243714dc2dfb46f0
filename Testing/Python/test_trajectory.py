"""The shared curvilinear conversion and the paper's metrics, on curves with known answers."""

import json

import numpy as np
import pytest

from CatheterRLPlannerLib.anatomy.grid import assemble_grid
from CatheterRLPlannerLib.errors import PlannerInputError
from CatheterRLPlannerLib.trajectory import (clearance_along, corridor_trajectory, curvilinear_trajectory,
                                                         evaluate_path, menger_curvature, resample_polyline,
                                                         trajectory_metrics)
from CatheterRLPlannerLib.markups import curve_markup, read_curve_points_ras, write_markups


def circle(radius, count, centre=(0.0, 0.0, 0.0), arc=np.pi):
    angle = np.linspace(0, arc, count)
    return np.stack([radius * np.cos(angle), radius * np.sin(angle), np.zeros(count)], axis=1) + centre


def test_curvature_of_a_circle_is_its_inverse_radius():
    for radius in (5.0, 40.0, 71.4):
        curvature = menger_curvature(circle(radius, 50))
        np.testing.assert_allclose(curvature, 1.0 / radius, rtol=1e-9)


def test_straight_line_has_zero_curvature_and_exact_length():
    points = np.linspace([0, 0, 0], [30.0, 40.0, 0.0], 51)
    metrics = trajectory_metrics(points)
    assert metrics.max_curvature_per_mm < 1e-12 and metrics.smoothness_index < 1e-10
    assert metrics.length_mm == pytest.approx(50.0, rel=1e-12)


def test_right_angle_corner():
    step = 0.5
    leg = np.arange(0, 10 + step / 2, step)
    points = np.vstack([np.stack([leg, np.zeros_like(leg), np.zeros_like(leg)], 1),
                        np.stack([np.full(len(leg) - 1, 10.0), leg[1:], np.zeros(len(leg) - 1)], 1)])
    metrics = trajectory_metrics(points, kappa_max_per_mm=0.014)
    # The circle through (10-h, 0), (10, 0), (10, h) has radius h / sqrt(2).
    assert metrics.max_curvature_per_mm == pytest.approx(np.sqrt(2) / step, rel=1e-12)
    assert metrics.smoothness_index == pytest.approx(np.sqrt(2) / step / 0.014, rel=1e-12)
    assert metrics.length_mm == pytest.approx(20.0, rel=1e-12)


def test_spline_through_circle_waypoints_recovers_radius_and_fixed_step():
    waypoints = circle(30.0, 13, arc=np.pi / 2)
    points = curvilinear_trajectory(waypoints, step_mm=0.5)
    spacing = np.linalg.norm(np.diff(points, axis=0), axis=1)
    np.testing.assert_allclose(spacing, spacing.mean(), rtol=1e-3)
    assert spacing.mean() == pytest.approx(0.5, rel=0.01)
    np.testing.assert_allclose(points[0], waypoints[0], atol=1e-9)
    np.testing.assert_allclose(points[-1], waypoints[-1], atol=1e-9)
    interior = menger_curvature(points)[20:-20]    # away from the natural end conditions
    np.testing.assert_allclose(interior, 1 / 30.0, rtol=0.02)
    assert trajectory_metrics(points).length_mm == pytest.approx(np.pi / 2 * 30.0, rel=1e-3)


def test_spline_interpolates_every_waypoint():
    rng = np.random.default_rng(4)
    waypoints = np.cumsum(rng.normal(size=(8, 3)) * 5, axis=0)
    points = curvilinear_trajectory(waypoints, step_mm=0.05)
    for w in waypoints:
        assert np.linalg.norm(points - w, axis=1).min() < 0.05


def wall_grid(radius_mm):
    shape = (40, 40)
    occupied = np.zeros(shape, bool)
    occupied[:, 0] = True                     # obstacle row at v = 0
    matrix = np.array([[1.0, 0, 0], [0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]])   # (u, v) -> (R, S)
    return assemble_grid({"outside_brain": np.zeros(shape, bool), "vessels": occupied}, None, matrix, radius_mm, {})


def test_clearance_metrics_and_collision_flag():
    grid = wall_grid(1.25)
    path = np.array([[5.0, 0.0, 3.0], [30.0, 0.0, 8.0]])      # S rises from 3 to 8 mm above the wall
    points, metrics = evaluate_path(path, grid, step_mm=0.5)
    assert metrics.min_clearance_mm == pytest.approx(3.0, abs=1e-6)
    assert metrics.mean_clearance_mm == pytest.approx(5.5, abs=0.05)
    assert metrics.collision_free and metrics.feasible
    low = np.array([[5.0, 0.0, 3.0], [30.0, 0.0, 1.0]])
    _, metrics = evaluate_path(low, grid, step_mm=0.5)
    assert metrics.min_clearance_mm == pytest.approx(1.0, abs=1e-6)
    assert not metrics.collision_free and not metrics.feasible


def test_markups_file_validates_against_slicer_schema(tmp_path):
    import jsonschema
    from pathlib import Path
    schema_path = Path(__file__).resolve().parent / "data" / "markups-schema-v1.0.3.json"
    schema = json.loads(schema_path.read_text(encoding="utf-8"))
    points = circle(20.0, 30)
    path = tmp_path / "curve.mrk.json"
    write_markups(path, [curve_markup(points, "astar-trajectory", measurements={"length": (10.0, "mm")})])
    jsonschema.validate(json.loads(path.read_text(encoding="utf-8")), schema)
    np.testing.assert_allclose(read_curve_points_ras(path)[0], points)


# --- the corridor conversion ------------------------------------------------------------------
def open_grid_2d(shape, occupied, radius_mm, spacing_mm=1.0):
    matrix = np.array([[spacing_mm, 0, 0], [0, 0, 0], [0, spacing_mm, 0], [0, 0, 1.0]])
    return assemble_grid({"outside_brain": np.zeros(shape, bool), "vessels": occupied}, None, matrix, radius_mm, {},
                         entry_min_height_mm=None)


def staircase(start, count):
    """8-connected cells along the line of slope 1/3 (rounded), as a grid planner returns them."""
    u = np.arange(count)
    return np.stack([start[0] + u, start[1] + np.round(u / 3.0)], axis=1).astype(float)


def test_corridor_reads_a_staircase_as_the_line_it_stands_for():
    occupied = np.zeros((60, 30), bool)
    occupied[:, 29] = True
    grid = open_grid_2d((60, 30), occupied, radius_mm=1.0)
    cells = staircase((5, 5), 45)
    waypoints = grid.index_to_ras_points(cells)
    corridor, metrics = evaluate_path(waypoints, grid)
    _, interpolated = evaluate_path(waypoints, grid, conversion="interpolating")
    np.testing.assert_allclose(corridor[0], waypoints[0], atol=1e-9)
    np.testing.assert_allclose(corridor[-1], waypoints[-1], atol=1e-9)
    assert interpolated.max_curvature_per_mm > 0.3           # voxel corners
    assert metrics.max_curvature_per_mm < 0.02               # the line, bent within a cell at most
    # Within the tolerance (one voxel) of the path, everywhere.
    dense_path = resample_polyline(waypoints, 0.05)
    assert max(np.linalg.norm(dense_path - p, axis=1).min() for p in corridor) <= 1.0 + 1e-6
    assert metrics.collision_free


def test_corridor_keeps_clearance_round_an_obstacle_corner():
    shape = (50, 50)
    occupied = np.zeros(shape, bool)
    occupied[20:, :30] = True                                 # a block; the path turns round its corner
    grid = open_grid_2d(shape, occupied, radius_mm=2.0)
    legs = [np.stack([np.full(30, 17.0), np.arange(2, 32)], 1), np.stack([np.arange(18, 45), np.full(27, 31.0)], 1)]
    # The path hugs the block at 3 cells, the corner at sqrt(2) cells short of the radius-free line.
    cells = np.vstack([legs[0][:-1], [[17.0, 31.0]], legs[1]])
    assert grid.free[tuple(cells.astype(int).T)].all()
    waypoints = grid.index_to_ras_points(cells)
    points, metrics = evaluate_path(waypoints, grid, step_mm=0.5)
    assert metrics.collision_free, metrics
    assert clearance_along(grid, points).min() >= grid.catheter_radius_mm - 1e-6
    _, interpolated = evaluate_path(waypoints, grid, conversion="interpolating")
    assert metrics.max_curvature_per_mm < interpolated.max_curvature_per_mm


def test_corridor_returns_an_unsafe_path_as_it_is():
    """A path that itself comes closer than the radius is not smoothed into looking safe."""
    grid = wall_grid(1.25)
    low = np.array([[5.0, 0.0, 3.0], [30.0, 0.0, 1.0]])
    _, metrics = evaluate_path(low, grid, step_mm=0.5)
    assert metrics.min_clearance_mm == pytest.approx(1.0, abs=1e-6) and not metrics.collision_free


def test_conversion_options_are_checked():
    grid = wall_grid(1.0)
    path = np.array([[5.0, 0.0, 3.0], [30.0, 0.0, 8.0]])
    with pytest.raises(PlannerInputError, match="conversion"):
        evaluate_path(path, grid, conversion="bezier")
    with pytest.raises(PlannerInputError, match="tolerance"):
        corridor_trajectory(path, grid, tolerance_mm=-1.0)
    with pytest.raises(PlannerInputError, match="step"):
        corridor_trajectory(path, grid, step_mm=0.0)


def test_smoothing_fit_solves_each_paths_normal_equations():
    """The stacked banded solve equals a dense solve of each path's own system, ends fixed."""
    from CatheterRLPlannerLib.trajectory import smoothing_fit

    rng = np.random.default_rng(5)
    paths = [rng.normal(size=(n, 3)) for n in (3, 4, 12, 30)]
    weights = [rng.uniform(0.5, 3.0, len(p)) for p in paths]
    stiffness = [7.0, 0.3, 40.0, 2.0]
    for path, weight, s, fitted in zip(paths, weights, stiffness, smoothing_fit(paths, weights, stiffness)):
        n = len(path)
        second = np.zeros((n - 2, n))
        for i in range(n - 2):
            second[i, i:i + 3] = [1.0, -2.0, 1.0]
        normal = np.diag(weight) + s * second.T @ second
        interior, ends = np.arange(1, n - 1), [0, n - 1]
        rhs = (weight[:, None] * path)[interior] - normal[np.ix_(interior, ends)] @ path[ends]
        expected = np.linalg.solve(normal[np.ix_(interior, interior)], rhs)
        np.testing.assert_allclose(fitted[1:-1], expected, atol=1e-10)
        np.testing.assert_array_equal(fitted[[0, -1]], path[[0, -1]])


def test_batched_corridor_equals_one_path_at_a_time():
    from CatheterRLPlannerLib.trajectory import corridor_trajectories

    shape = (50, 50)
    occupied = np.zeros(shape, bool)
    occupied[20:, :30] = True
    grid = open_grid_2d(shape, occupied, radius_mm=2.0)
    corner = np.vstack([np.stack([np.full(29, 17.0), np.arange(2, 31)], 1), [[17.0, 31.0]],
                        np.stack([np.arange(18, 45), np.full(27, 31.0)], 1)])
    paths = [grid.index_to_ras_points(cells) for cells in (corner, staircase((2, 35), 40), corner[:2],
                                                           corner[5:40])]
    batched = corridor_trajectories(paths, grid)
    for path, together in zip(paths, batched):
        np.testing.assert_allclose(together, corridor_trajectory(path, grid), atol=1e-12)


def test_clearance_on_a_map_without_obstacles_is_infinite_and_collision_free():
    from CatheterRLPlannerLib.space.validity import clearance_along
    from CatheterRLPlannerLib.trajectory import evaluate_path
    from CatheterRLPlannerLib.anatomy.synthetic import synthetic_map

    grid = synthetic_map((40, 40), seed=0, obstacle_fraction=0.0)
    points = grid.index_to_ras_points(np.array([[4.0, 20.0], [33.0, 24.0]]))
    assert np.isinf(clearance_along(grid, points)).all()
    _, metrics = evaluate_path(points, grid)
    assert metrics.collision_free and metrics.feasible
