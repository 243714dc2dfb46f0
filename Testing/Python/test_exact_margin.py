"""The margin holds by exact distance, not only by the interpolated clearance map.

The planners read the clearance map, exact at voxel centres and interpolated between them, which
overstates the distance near an obstacle. A path the map certifies can come inside a margin; the
measurement finds it by exact distance to the structure's voxel centres (checked here against a
brute-force reference), calls it infeasible, and ``plan_and_measure`` plans it again with the
margins raised until it keeps them.
"""

from __future__ import annotations

import numpy as np
import pytest

from CatheterRLPlannerLib.anatomy.grid import assemble_grid
from CatheterRLPlannerLib.trajectory import EXACT_SAMPLE_MM, margin_shortfall_mm
from CatheterRLPlannerLib.device import default_device
from CatheterRLPlannerLib.planning import PlanningProblem, make_planner
from CatheterRLPlannerLib.planning.measure import plan_and_measure
from CatheterRLPlannerLib.trajectory import trajectory_metrics

RADIUS_MM = 1.25
MARGIN_MM = 1.0
SPACING_MM = 2.0


def _grid(points, shape=(24, 24, 24)):
    """A 2 mm grid whose vessels are single voxels (the interpolation's worst case), 1 mm margin."""
    vessels = np.zeros(shape, bool)
    for point in points:
        vessels[tuple(point)] = True
    empty = np.zeros(shape, bool)
    matrix = np.diag([SPACING_MM, SPACING_MM, SPACING_MM, 1.0])
    return assemble_grid({"outside_brain": empty, "vessels": vessels, "cst": empty}, None, matrix, RADIUS_MM, {},
                         margins_mm={"vessels": MARGIN_MM, "cst": MARGIN_MM})


def _brute_shortfall(grid, points_ras):
    """The reference: the polyline read every 0.005 mm, against every vessel voxel centre."""
    points = np.asarray(points_ras, float)
    dense = [points[0]]
    for a, b in zip(points[:-1], points[1:]):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / 0.005)))
        dense.extend(a + (b - a) * (np.arange(1, n + 1) / n)[:, None])
    dense = np.array(dense)
    centres = grid.index_to_ras_points(np.argwhere(grid.masks["vessels"]).astype(float))
    distance = min(np.linalg.norm(dense[i:i + 2000, None] - centres[None], axis=2).min()
                   for i in range(0, len(dense), 2000))
    return RADIUS_MM + MARGIN_MM - distance


def test_the_exact_shortfall_agrees_with_a_brute_force_reference():
    rng = np.random.default_rng(4)
    grid = _grid(rng.integers(6, 18, size=(12, 3)))
    for _ in range(25):
        points = rng.uniform(4, 44, size=(int(rng.integers(2, 6)), 3))
        found, _ = margin_shortfall_mm(grid, points)
        reference = _brute_shortfall(grid, points)
        # Conservative (never says a margin is kept that is not), and within half a sample gap of
        # the reference (itself read every 0.005 mm, so up to 0.0025 mm short of the truth).
        assert max(reference, 0.0) - 1e-9 <= found <= max(reference + 0.5 * EXACT_SAMPLE_MM + 0.0025, 0.0) + 1e-6


def test_a_path_the_interpolated_map_certifies_can_break_a_margin_and_is_infeasible():
    grid = _grid([(12, 12, 12)])
    centre = grid.index_to_ras_points(np.array([12.0, 12.0, 12.0]))
    # Straight lines past the voxel, offset diagonally: the map is interpolated across the cell.
    found = None
    for offset in np.linspace(2.0, 3.5, 61):
        direction = np.array([1.0, 0.0, 0.0])
        side = np.array([0.0, 1.0, 1.0]) / np.sqrt(2.0)
        points = centre + side * offset + direction * np.linspace(-10, 10, 201)[:, None]
        metrics = trajectory_metrics(points, grid, 0.014, step_mm=0.1)
        if metrics.collision_free and metrics.margin_shortfall_mm > 0.05:
            found = metrics
            break
    assert found is not None, "no offset where the map and the exact distance disagree"
    assert not found.feasible and not found.margins_kept
    assert "inside the vessels's margin by exact distance" in found.constraint_failure(RADIUS_MM)


@pytest.mark.parametrize("planner_name", ["arcs", "lattice"])
def test_every_success_keeps_the_margin_by_exact_distance_after_planning_again(planner_name):
    rng = np.random.default_rng(1)
    grid = _grid(rng.integers(7, 17, size=(10, 3)))
    planner = make_planner(planner_name)
    device = default_device(diameter_mm=2 * RADIUS_MM)
    raised = successes = 0
    free = np.argwhere(~grid.occupancy)
    for _ in range(12):
        start = tuple(int(v) for v in free[rng.integers(len(free))])
        goal = tuple(int(v) for v in free[rng.integers(len(free))])
        if np.linalg.norm(np.subtract(start, goal)) < 8:
            continue
        problem = PlanningProblem(grid, start, goal, budget_s=5.0, device=device, objective="shortest")
        measured = plan_and_measure(planner, problem)
        raised += measured.result.record.get("margin_raises", 0) > 0
        if measured.result.success:
            successes += 1
            assert measured.metrics.margin_shortfall_mm == 0.0
            assert _brute_shortfall(grid, measured.trajectory_ras) <= 1e-6
    assert successes >= 3
    assert raised >= 1, "no plan needed its margins raised: the test exercises nothing"
