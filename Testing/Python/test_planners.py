"""A* and RRT*: admissible paths, optimality against scikit-image, determinism, the shared interface."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st
from skimage.graph import MCP_Geometric

from CatheterRLPlannerLib.anatomy.grid import assemble_grid
from CatheterRLPlannerLib.errors import PlannerInputError
from CatheterRLPlannerLib.planning import PlanningProblem, make_planner, planner_names
from CatheterRLPlannerLib.space.gridgraph import neighbour_offsets
from CatheterRLPlannerLib.space.gridgraph import padded_free_grid
from CatheterRLPlannerLib.space.validity import segment_free


def random_grid(seed, shape, density, spacing=None):
    rng = np.random.default_rng(seed)
    occupied = rng.random(shape) < density
    ndim = len(shape)
    spacing = np.ones(ndim) if spacing is None else np.asarray(spacing, float)
    matrix = np.zeros((4, ndim + 1))
    matrix[:ndim, :ndim] = np.diag(spacing)
    matrix[3, ndim] = 1.0
    grid = assemble_grid({"outside_brain": occupied, "vessels": np.zeros(shape, bool)}, None, matrix, 0.0, {},
                         entry_min_height_mm=None)
    return grid, rng


def two_free_cells(grid, rng):
    free = np.argwhere(grid.free)
    a, b = rng.choice(len(free), 2, replace=False)
    return tuple(int(v) for v in free[a]), tuple(int(v) for v in free[b])


def mcp_cost(grid, start, goal):
    costs = np.where(grid.free, 1.0, np.inf)
    mcp = MCP_Geometric(costs, fully_connected=True, sampling=tuple(grid.spacing_mm))
    cumulative, _ = mcp.find_costs([start], [goal])
    return cumulative[goal]


def box_rule_cost(grid, start, goal):
    """Dijkstra (scipy) on the graph whose moves need every cell of their box free."""
    from itertools import product

    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    shape = np.asarray(grid.shape)
    index = np.arange(grid.free.size).reshape(grid.shape)
    rows, cols, weights = [], [], []
    for move in neighbour_offsets(grid.ndim):
        cells = np.argwhere(grid.free)
        targets = cells + move
        ok = np.all((targets >= 0) & (targets < shape), axis=1)
        for bits in product((0, 1), repeat=grid.ndim):
            partial = cells + move * np.asarray(bits)
            inside = np.all((partial >= 0) & (partial < shape), axis=1)
            ok &= inside
            ok[inside] &= grid.free[tuple(partial[inside].T)]
        rows.append(index[tuple(cells[ok].T)])
        cols.append(index[tuple(targets[ok].T)])
        weights.append(np.full(ok.sum(), np.linalg.norm(move * grid.spacing_mm)))
    graph = coo_matrix((np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))),
                       shape=(grid.free.size,) * 2).tocsr()
    return dijkstra(graph, indices=index[start])[index[goal]]


def assert_admissible(grid, result, start, goal):
    cells = result.waypoints_ijk.astype(int)
    assert np.array_equal(result.waypoints_ijk, cells), "A* returns grid cells"
    assert tuple(cells[0]) == start and tuple(cells[-1]) == goal
    steps = np.diff(cells, axis=0)
    assert np.all(np.abs(steps).max(axis=1) == 1), "every step moves to an adjacent cell"
    assert grid.free[tuple(cells.T)].all(), "every cell on the path is free"
    for cell, step in zip(cells[:-1], steps):
        for axis in np.flatnonzero(step):
            side = cell.copy()
            side[axis] += step[axis]
            assert grid.free[tuple(side)], "a diagonal move never squeezes past an occupied cell of its box"
    np.testing.assert_allclose(result.waypoints_ras, grid.index_to_ras_points(cells))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), ndim=st.sampled_from([2, 3]), density=st.floats(0.0, 0.45),
       anisotropic=st.booleans())
def test_astar_paths_are_admissible_and_optimal(seed, ndim, density, anisotropic):
    shape = (40, 35) if ndim == 2 else (14, 12, 11)
    spacing = ([0.7, 1.3] if ndim == 2 else [0.6, 1.0, 1.8]) if anisotropic else None
    grid, rng = random_grid(seed, shape, density, spacing)
    if grid.free.sum() < 2:
        return
    start, goal = two_free_cells(grid, rng)
    problem = PlanningProblem(grid, start, goal)
    result = make_planner("astar").solve(problem)
    reference = box_rule_cost(grid, start, goal)
    if not np.isfinite(reference):
        assert not result.success and result.reason.startswith("unreachable")
    else:
        assert result.success
        assert_admissible(grid, result, start, goal)
        path_cost = np.linalg.norm(np.diff(result.waypoints_ijk, axis=0) * grid.spacing_mm, axis=1).sum()
        np.testing.assert_allclose(path_cost, result.stats["cost_mm"], rtol=1e-9)
        np.testing.assert_allclose(result.stats["cost_mm"], reference, rtol=1e-9)
    # Without the box rule the graph is scikit-image MCP's.
    cutting = make_planner("astar", corner_cutting=True).solve(problem)
    mcp = mcp_cost(grid, start, goal)
    assert cutting.success == bool(np.isfinite(mcp))
    if cutting.success:
        np.testing.assert_allclose(cutting.stats["cost_mm"], mcp, rtol=1e-9)


def test_astar_moves_are_8_and_26_connected():
    assert len(neighbour_offsets(2)) == 8 and len(neighbour_offsets(3)) == 26


def test_astar_clearance_weight_keeps_away_from_obstacles():
    shape = (41, 41)
    occupied = np.zeros(shape, bool)
    occupied[20, 5:36] = True                       # a wall with the straight line grazing its end
    matrix = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 0], [0, 0, 1.0]])
    grid = assemble_grid({"outside_brain": np.zeros(shape, bool), "vessels": occupied}, None, matrix, 0.0, {})
    problem = PlanningProblem(grid, (10, 36), (30, 36))
    plain = make_planner("astar").solve(problem)
    weighted = make_planner("astar", clearance_weight=5.0, clearance_reference_mm=6.0).solve(problem)
    clearance = lambda r: grid.clearance_mm[tuple(r.waypoints_ijk.astype(int).T)].min()
    assert clearance(weighted) > clearance(plain)
    assert weighted.stats["cost_mm"] >= plain.stats["cost_mm"]


def test_unreachable_target():
    shape = (20, 20)
    wall = np.zeros(shape, bool)
    wall[10, :] = True
    matrix = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 0], [0, 0, 1.0]])
    grid = assemble_grid({"outside_brain": np.zeros(shape, bool), "vessels": wall}, None, matrix, 0.0, {})
    problem = PlanningProblem(grid, (2, 2), (18, 18), max_iterations=2000)
    for name in ("astar", "rrtstar"):
        result = make_planner(name).solve(problem)
        assert not result.success and result.reason
    assert make_planner("astar").solve(problem).reason.startswith("unreachable")


def test_problem_validation():
    grid, _ = random_grid(0, (10, 10), 0.0)
    with pytest.raises(PlannerInputError, match="outside the grid"):
        PlanningProblem(grid, (0, 0), (10, 3)).validate()
    with pytest.raises(PlannerInputError, match="coordinates"):
        PlanningProblem(grid, (0, 0, 0), (1, 1)).validate()
    with pytest.raises(PlannerInputError, match="unknown planner"):
        make_planner("dijkstra")
    with pytest.raises(PlannerInputError, match="has no option 'itterations'"):
        make_planner("rrtstar", itterations=10)
    assert {"astar", "rrtstar"} <= set(planner_names())


def supercover(grid, a, b, samples=20000):
    """Voxels touched by the segment, found by dense sampling (a slow but independent reference)."""
    t = np.linspace(0, 1, samples)[:, None]
    points = a + t * (b - a)
    return {tuple(c) for c in np.floor(points + 0.5).astype(int)}


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 100_000), ndim=st.sampled_from([2, 3]))
def test_segment_check_matches_dense_sampling(seed, ndim):
    shape = (12, 11) if ndim == 2 else (9, 8, 7)
    grid, rng = random_grid(seed, shape, 0.15)
    flat, strides, _ = padded_free_grid(grid)
    a = rng.uniform(-0.49, np.asarray(shape) - 0.51)
    b = rng.uniform(-0.49, np.asarray(shape) - 0.51)
    touched = supercover(grid, a, b)
    sampled_free = all(grid.free[c] for c in touched)
    exact = segment_free(flat, strides, a, b)
    if exact:
        assert sampled_free, "a segment declared free must not touch an occupied voxel"
    # Dense sampling can only miss voxels grazed within a hair, so 'blocked' may be stricter.


@pytest.mark.parametrize("ndim", [2, 3])
def test_rrtstar_is_collision_free_and_deterministic(ndim):
    from CatheterRLPlannerLib.space.validity import clearance_along
    from CatheterRLPlannerLib.anatomy.synthetic import synthetic_map

    shape = (60, 50) if ndim == 2 else (30, 28, 26)
    grid = synthetic_map(shape, seed=7, obstacle_fraction=0.2, catheter_radius_mm=1.0)
    start, goal = two_free_cells(grid, np.random.default_rng(7))
    problem = PlanningProblem(grid, start, goal, max_iterations=4000, seed=11)
    first = make_planner("rrtstar").solve(problem)
    second = make_planner("rrtstar").solve(problem)
    assert first.success
    np.testing.assert_array_equal(first.waypoints_ijk, second.waypoints_ijk)
    untimed = lambda stats: {k: v for k, v in stats.items() if k != "search_s"}      # a time is no outcome
    assert untimed(first.stats) == untimed(second.stats)
    other_seed = make_planner("rrtstar").solve(PlanningProblem(grid, start, goal, max_iterations=4000, seed=12))
    assert not np.array_equal(first.waypoints_ijk, other_seed.waypoints_ijk)
    np.testing.assert_allclose(first.waypoints_ijk[0], start)
    np.testing.assert_allclose(first.waypoints_ijk[-1], goal)
    flat, strides, _ = padded_free_grid(grid)
    for a, b in zip(first.waypoints_ijk[:-1], first.waypoints_ijk[1:]):
        assert segment_free(flat, strides, a, b)
        assert all(grid.free[c] for c in supercover(grid, a, b, 4000))
        # Every point's interpolation stencil is free, so the clearance the metrics interpolate
        # keeps the catheter radius all along.
        points = a + np.linspace(0, 1, 2000)[:, None] * (b - a)
        for corner in np.ndindex(*(2,) * ndim):
            stencil = np.where(np.asarray(corner, bool), np.ceil(points), np.floor(points)).astype(int)
            assert grid.free[tuple(stencil.T)].all()
        assert clearance_along(grid, grid.index_to_ras_points(points)).min() >= grid.catheter_radius_mm - 1e-6
    length = np.linalg.norm(np.diff(first.waypoints_ijk, axis=0) * grid.spacing_mm, axis=1).sum()
    np.testing.assert_allclose(length, first.stats["cost_mm"], rtol=1e-9)


def test_rrtstar_improves_with_budget_and_stays_above_straight_line():
    grid, rng = random_grid(3, (80, 80), 0.03)
    start, goal = (2, 2), (77, 75)
    grid.occupancy[start] = grid.occupancy[goal] = False
    short = make_planner("rrtstar").solve(PlanningProblem(grid, start, goal, max_iterations=3000, seed=1))
    long = make_planner("rrtstar").solve(PlanningProblem(grid, start, goal, max_iterations=20000, seed=1))
    straight = np.linalg.norm(np.subtract(goal, start))
    assert short.success and long.success
    assert long.stats["cost_mm"] <= short.stats["cost_mm"] + 1e-9
    assert long.stats["cost_mm"] >= straight - 1e-9
