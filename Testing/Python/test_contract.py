"""The planner contract: statuses, typed refusals, options by name, preparation once per grid, and
the one validity checker agreeing with itself across its kernels."""

from __future__ import annotations

import numpy as np
import pytest

from CatheterRLPlannerLib.anatomy.grid import assemble_grid
from CatheterRLPlannerLib.anatomy.synthetic import synthetic_map
from CatheterRLPlannerLib.errors import PlannerInputError
from CatheterRLPlannerLib.planning import (InvalidProblemError, PlanningProblem, PlanStatus, make_planner,
                                           planner_names, planner_options)
from CatheterRLPlannerLib.planning.measure import plan_and_measure
from CatheterRLPlannerLib.space.gridgraph import from_padded_flat, neighbour_offsets, padded_strides, to_padded_flat
from CatheterRLPlannerLib.space.validity import ValidityChecker, box_move_free
from CatheterRLPlannerLib.style import PLANNER_COLORS, STRUCTURE_COLORS, hex_color


def _walled_grid(sealed: bool):
    """A 20 x 20 map split by a wall at i = 10, with a gap at j = 15 unless sealed."""
    vessels = np.zeros((20, 20), bool)
    vessels[10, :] = True
    if not sealed:
        vessels[10, 15] = False
    matrix = np.array([[1.0, 0, 0], [0, 1, 0], [0, 0, 0], [0, 0, 1]])
    empty = np.zeros_like(vessels)
    return assemble_grid({"outside_brain": empty, "vessels": vessels, "cst": empty}, None, matrix, 0.0, {},
                         entry_min_height_mm=None)


def test_statuses_say_how_a_plan_ended():
    open_grid, sealed = _walled_grid(False), _walled_grid(True)
    astar = make_planner("astar")
    assert astar.solve(PlanningProblem(open_grid, (2, 2), (17, 2))).status is PlanStatus.EXACT_SOLUTION
    unreachable = astar.solve(PlanningProblem(sealed, (2, 2), (17, 2)))
    assert unreachable.status is PlanStatus.UNREACHABLE and not unreachable.success and unreachable.reason
    limited = make_planner("astar", max_expansions=3).solve(PlanningProblem(open_grid, (2, 2), (17, 2)))
    assert limited.status is PlanStatus.TIMEOUT
    rrt = make_planner("rrtstar").solve(PlanningProblem(sealed, (2, 2), (17, 2), max_iterations=300))
    assert rrt.status is PlanStatus.TIMEOUT and len(rrt.waypoints_ijk) == 0


@pytest.mark.parametrize("cell, role", [((10, 3), "target"), ((40, 3), "target"), ((2,), "target")])
def test_invalid_problems_raise_a_typed_error_naming_the_role(cell, role):
    grid = _walled_grid(True)
    with pytest.raises(InvalidProblemError) as caught:
        make_planner("astar").solve(PlanningProblem(grid, (2, 2), cell))
    assert caught.value.role == role and isinstance(caught.value, PlannerInputError)
    with pytest.raises(InvalidProblemError) as caught:
        make_planner("astar").solve(PlanningProblem(grid, (10, 0), (2, 2)))
    assert caught.value.role == "entry"


def test_options_are_checked_by_name_and_listed():
    assert planner_names() == ["arcs", "astar", "ga3c", "lattice", "rrtstar"]
    assert "clearance_weight" in planner_options("astar") and "prepared" not in planner_options("astar")
    with pytest.raises(PlannerInputError, match="has no option 'k'.*clearance_weight"):
        make_planner("astar", k=3)
    with pytest.raises(PlannerInputError, match="unknown planner 'dijkstra'"):
        make_planner("dijkstra")


@pytest.mark.parametrize("name", ["astar", "rrtstar"])
def test_preparation_is_built_once_per_grid(name):
    planner = make_planner(name)
    first, second = (synthetic_map((20, 20), seed=1, obstacle_fraction=0.0) for _ in range(2))
    planner.prepare(first)
    for seed in range(3):
        assert planner.solve(PlanningProblem(first, (2, 2), (17, 2), max_iterations=400, seed=seed)).success
    assert planner.prepared.builds == 1
    planner.solve(PlanningProblem(second, (2, 2), (17, 2), max_iterations=400))
    assert planner.prepared.builds == 2


def test_plan_and_measure_records_the_metrics_of_a_reached_path_only():
    grid = _walled_grid(False)
    measured = plan_and_measure(make_planner("astar"), PlanningProblem(grid, (2, 2), (17, 2)))
    record = measured.record()
    # The detour through the one-cell gap bends far beyond any catheter: reached, measured, no success.
    assert record["reached"] and record["length_mm"] > 15 and record["success"] == record["feasible"] is False
    assert record["status"] == "infeasible" and "curvature" in record["reason"]
    assert np.allclose(measured.trajectory_ras[0], grid.index_to_ras_points(np.array([[2.0, 2.0]]))[0])
    straight = plan_and_measure(make_planner("astar"), PlanningProblem(grid, (2, 2), (2, 17))).record()
    assert straight["success"] and straight["status"] == "exact_solution" and straight["feasible"]
    failed = plan_and_measure(make_planner("astar"), PlanningProblem(_walled_grid(True), (2, 2), (17, 2))).record()
    assert not failed["success"] and not failed["reached"] and failed["status"] == "unreachable"
    assert "length_mm" not in failed


def test_padded_flat_conversion_round_trips():
    rng = np.random.default_rng(0)
    shape = (7, 9, 5)
    for pad in (1, 3, (2, 2, 0)):
        padded = np.asarray(shape) + 2 * np.asarray(pad)
        strides = padded_strides(padded)
        cells = rng.integers(0, shape, size=(50, 3))
        flat = to_padded_flat(cells, strides, pad, offset=11)
        assert np.array_equal(from_padded_flat(flat, padded, pad, offset=11), cells)
        assert np.array_equal(flat - 11, np.ravel_multi_index(tuple((cells + pad).T), tuple(padded)))


@pytest.mark.parametrize("ndim", [2, 3])
def test_the_box_rule_is_one_rule_in_the_planners_and_the_environment(ndim):
    """The planners' tabulated box rule and the environment's kernel agree on every move of a random map."""
    grid = synthetic_map((14,) * ndim, seed=ndim, obstacle_fraction=0.3)
    checker = ValidityChecker(grid)
    # The environment's 3D layout: padded by one, a 2D map as k = 1.
    occupancy = np.pad(grid.occupancy if ndim == 3 else grid.occupancy[..., None],
                       [(1, 1)] * ndim + ([(0, 0)] if ndim == 2 else []), constant_values=True).astype(np.uint8)
    stride_i, stride_j = occupancy.shape[1] * occupancy.shape[2], occupancy.shape[2]
    moves = neighbour_offsets(ndim)
    moves3 = np.zeros((len(moves), 3), np.int64)
    moves3[:, :ndim] = moves
    checked = 0
    for cell in np.argwhere(grid.free):
        index3 = np.zeros(3, np.int64)
        index3[:ndim] = cell + 1
        position = int(np.ravel_multi_index(tuple(index3), occupancy.shape))
        for a, move in enumerate(moves):
            target = cell + move
            if np.any(target < 0) or np.any(target >= grid.shape):
                continue
            assert checker.move_valid(cell, move) == bool(box_move_free(position, moves3, a, stride_i, stride_j,
                                                                        occupancy.ravel())), (cell, move)
            checked += 1
    assert checked > 100


def test_segments_that_pass_the_segment_rule_pass_the_point_rule():
    grid = synthetic_map((30, 30), seed=5, obstacle_fraction=0.2, catheter_radius_mm=0.5)
    checker = ValidityChecker(grid)
    rng = np.random.default_rng(1)
    free = np.argwhere(grid.free)
    passed = 0
    for _ in range(300):
        a, b = free[rng.integers(len(free), size=2)].astype(float)
        if checker.segment_valid(a, b):
            passed += 1
            samples = a + np.linspace(0, 1, 200)[:, None] * (b - a)
            assert checker.points_valid(samples).all()
            assert checker.polylines_valid([np.vstack([a, b])])[0]
    assert passed > 10


def test_one_colour_table():
    assert set(PLANNER_COLORS) == set(planner_names())
    assert STRUCTURE_COLORS["cst"] == (0.1, 0.3, 0.9)
    assert hex_color((1.0, 0.0, 0.5)) == "#ff0080"


def test_ga3c_prepares_its_environment_once_per_grid(monkeypatch):
    from CatheterRLPlannerLib.planning import ga3c_planner

    calls = []
    real = ga3c_planner.make_env
    monkeypatch.setattr(ga3c_planner, "make_env", lambda *a, **k: calls.append(1) or real(*a, **k))
    # A 2 mm catheter: the shipped policy serves 1 to 3 mm.
    grid = synthetic_map((32, 32), seed=2, obstacle_fraction=0.05).with_catheter_radius(1.0)
    planner = make_planner("ga3c", k=4)
    planner.prepare(grid)
    free = np.argwhere(grid.free)
    for seed in range(3):
        planner.solve(PlanningProblem(grid, tuple(free[0]), tuple(free[-1]), seed=seed))
    assert len(calls) == 1
    other = synthetic_map((32, 32), seed=3, obstacle_fraction=0.05).with_catheter_radius(1.0)
    free = np.argwhere(other.free)
    planner.solve(PlanningProblem(other, tuple(free[0]), tuple(free[-1])))
    assert len(calls) == 2
