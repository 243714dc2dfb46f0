"""The device, the curvature-constrained planners (arcs, lattice) and feasibility as success.

Arc geometry is checked against closed forms; the planners against hand-built maps whose answer is
known (a blocked chord, an S-shaped maze, a sealed target, a hairpin no bounded-curvature curve can
turn), and every success of every planner against the metrics.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from CatheterRLPlannerLib.anatomy.grid import assemble_grid
from CatheterRLPlannerLib.anatomy.grid_io import save_grid
from CatheterRLPlannerLib.anatomy.synthetic import synthetic_map
from CatheterRLPlannerLib.cli import main
from conftest import ras_text
from CatheterRLPlannerLib.device import Device, device_from_dict, device_names, load_device
from CatheterRLPlannerLib.errors import EmptyMaskError, InputReadError, PlannerInputError
from CatheterRLPlannerLib.planning import PlanningProblem, PlanStatus, make_planner
from CatheterRLPlannerLib.planning.measure import plan_and_measure
from CatheterRLPlannerLib.space.curves import advance, arc_to_point, curve_samples, pack_pieces
from CatheterRLPlannerLib.space.validity import clearance_along
from CatheterRLPlannerLib.trajectory import menger_curvature, trajectory_metrics


def _map(vessels: np.ndarray, radius_mm: float, spacing_mm: float = 1.0, target=None):
    ndim = vessels.ndim
    matrix = np.zeros((4, ndim + 1))
    matrix[:ndim, :ndim] = np.eye(ndim) * spacing_mm
    matrix[3, ndim] = 1.0
    empty = np.zeros_like(vessels)
    return assemble_grid({"outside_brain": empty, "vessels": vessels, "cst": empty}, target, matrix, radius_mm, {},
                         entry_min_height_mm=None)


def _device(kappa: float, grid) -> Device:
    return Device(name="test", kappa_max_per_mm=kappa, diameter_mm=2 * grid.catheter_radius_mm)


def _assert_feasible(measured, grid, kappa):
    """An independent check of a success: the points' Menger curvature and the point rule."""
    points = measured.trajectory_ras
    assert measured.result.success and measured.metrics.feasible
    assert np.max(np.linalg.norm(np.diff(points, axis=0), axis=1)) <= 1.0 + 1e-9
    assert menger_curvature(points).max(initial=0.0) <= kappa * (1 + 1e-6) + 1e-7
    assert clearance_along(grid, points).min() >= grid.catheter_radius_mm - 1e-6


# --------------------------------------------------------------------------------------------
# Arc geometry
# --------------------------------------------------------------------------------------------
def test_the_closing_arc_ends_on_the_goal_with_its_closed_form_curvature():
    rng = np.random.default_rng(0)
    starts = rng.uniform(-50, 50, (200, 3))
    goals = starts + rng.uniform(-80, 80, (200, 3))
    headings = rng.normal(size=(200, 3))
    headings /= np.linalg.norm(headings, axis=1, keepdims=True)
    for start, goal, heading in zip(starts, goals, headings):
        arc = arc_to_point(start[None], heading[None], goal)
        if not arc["ok"][0]:
            continue
        chord = goal - start
        theta = math.acos(np.clip(heading @ chord / np.linalg.norm(chord), -1, 1))
        assert arc["kappa"][0] == pytest.approx(2 * math.sin(theta) / np.linalg.norm(chord), rel=1e-9, abs=1e-12)
        end, end_heading = advance(start[None], heading[None], arc["bend"], arc["kappa"], arc["length"])
        np.testing.assert_allclose(end[0], goal, atol=1e-8)
        assert np.linalg.norm(end_heading[0]) == pytest.approx(1.0)
        # Samples of the exact arc have exactly its curvature.
        piece = pack_pieces(start, heading, arc["bend"][0], arc["kappa"][0], arc["length"][0])[None]
        points = curve_samples(piece, 1, 0.5)
        np.testing.assert_allclose(points[-1], goal, atol=1e-8)
        curvature = menger_curvature(points)
        np.testing.assert_allclose(curvature, arc["kappa"][0], rtol=1e-6, atol=1e-9)


def _whole_curve_verdict(grid, checker, pieces):
    """The rule along the whole chain, looked up with scipy every 0.01 mm (independent of the compiled
    check's order and certification): True when every point keeps the radius, False when one is
    clearly under it, None inside the band where the compiled check may refuse a curve it cannot
    certify (within its smallest step times the Lipschitz bound of the radius, or of the grid's box)."""
    from scipy.ndimage import map_coordinates

    from CatheterRLPlannerLib.space.curves import MIN_ADVANCE_MM, CurveChecker

    dense_step = 0.01
    dense = CurveChecker(grid, step_mm=dense_step)
    samples = np.vstack([pieces[0, :3][None], dense.samples_mm(pieces)])[:, :grid.ndim] / checker.spacing[:grid.ndim]
    shape = np.asarray(grid.shape) - 1
    outside = np.any(samples < 0, axis=1) | np.any(samples > shape, axis=1)
    if outside.any():
        return False
    values = map_coordinates(np.asarray(grid.clearance_mm, float), samples.T, order=1, mode="nearest")
    bound = float(checker.certify[0])
    band = bound * (MIN_ADVANCE_MM + dense_step)
    edge = float(np.min(np.minimum(samples, shape - samples) * checker.spacing[:grid.ndim]))
    radius = grid.catheter_radius_mm
    if values.min() < radius - band:
        return False
    if values.min() >= radius + band and edge > MIN_ADVANCE_MM + dense_step:
        return True
    return None


def _agree(answers, expected) -> None:
    """The compiled answers match the dense reference wherever it is sure, and it is sure of most."""
    expected = list(expected)
    sure = np.array([value is not None for value in expected])
    assert sure.mean() > 0.9
    np.testing.assert_array_equal(np.asarray(answers)[sure], np.array([bool(v) for v in expected])[sure])


def _random_pieces(rng, shape, spacing_mm: float, count: int):
    """(arcs, straight runs), each (count, PIECE_WIDTH): random starts inside a grid of ``shape``
    cells of ``spacing_mm``, random headings (in the plane in 2D), curvatures up to 0.05 mm^-1,
    lengths 5-60 mm (so that many leave the grid)."""
    from CatheterRLPlannerLib.space.curves import pack_pieces, unit

    ndim = len(shape)
    starts = rng.uniform(0, 1, (count, 3)) * np.append(np.asarray(shape) - 1, [0] * (3 - ndim)) * spacing_mm
    headings = unit(rng.normal(size=(count, 3)) * ([1, 1, 1] if ndim == 3 else [1, 1, 0]))
    bends = unit(np.cross(headings, rng.normal(size=(count, 3)))) if ndim == 3 else \
        np.stack([-headings[:, 1], headings[:, 0], np.zeros(count)], axis=1) * rng.choice([-1, 1], (count, 1))
    arcs = pack_pieces(starts, headings, bends, rng.uniform(0, 0.05, count), rng.uniform(5, 60, count))
    straight = pack_pieces(starts, headings, np.zeros((count, 3)), np.zeros(count), rng.uniform(5, 60, count))
    return arcs, straight


@pytest.mark.parametrize("ndim", [2, 3])
def test_the_clearance_shortfall_is_what_every_sample_gives_and_zero_exactly_on_valid_curves(ndim):
    """The search guide of GA3C's re-aimed insertions: on random arcs through random vessels, the
    compiled shortfall equals the sum over the curve's samples of max(0, radius - clearance) times
    the step, each sample looked up with scipy (a sample outside the grid counting as a clearance
    of -1 mm); it is 0 exactly where the validity check says valid."""
    from scipy.ndimage import map_coordinates
    from CatheterRLPlannerLib.space.curves import CurveChecker

    rng = np.random.default_rng(40 + ndim)
    shape = (60, 50, 40)[:ndim]
    grid = _map(rng.random(shape) < 0.002, 1.0, spacing_mm=1.5)
    checker = CurveChecker(grid)
    count = 300
    arcs, _ = _random_pieces(rng, shape, 1.5, count)
    shortfall = checker.shortfall_each(arcs[:, None, :], np.ones(count, np.int64))
    expected = np.empty(count)
    for n in range(count):
        samples = checker.samples_mm(arcs[n:n + 1])[:, :ndim] / checker.spacing[:ndim]
        inside = np.all((samples >= 0) & (samples <= np.asarray(shape) - 1), axis=1)
        values = np.full(len(samples), -1.0)
        values[inside] = map_coordinates(np.asarray(grid.clearance_mm, float), samples[inside].T, order=1)
        expected[n] = np.maximum(0.0, grid.catheter_radius_mm - values).sum() * checker.step_mm
    np.testing.assert_allclose(shortfall, expected, rtol=1e-9, atol=1e-9)
    valid = checker.valid_each(arcs[:, None, :], np.ones(count, np.int64))
    assert 0.2 < valid.mean() < 0.95                 # both kinds are common
    # A valid curve has no shortfall at its samples; the whole-curve check refuses a few more, each
    # one under the radius (or within the check's tolerance of it) between two samples.
    assert np.all(shortfall[valid] == 0.0)
    refused = np.flatnonzero((shortfall == 0.0) & ~valid)
    assert len(refused) <= 0.02 * count
    assert all(_whole_curve_verdict(grid, checker, arcs[n:n + 1]) is not True for n in refused)


@pytest.mark.parametrize("ndim,distance_map", [(3, True), (2, True), (3, False)])
def test_the_certified_curve_check_answers_as_every_sample_would(ndim, distance_map):
    """Each lookup certifies the samples its clearance margin covers (the map's Lipschitz bound);
    on random chains through random vessels, the answers are those of looking up every sample, on a
    distance map and on a rough map whose bound is larger."""
    from CatheterRLPlannerLib.space.curves import CurveChecker

    rng = np.random.default_rng(ndim * 10 + distance_map)
    shape = (60, 50, 40)[:ndim]
    vessels = rng.random(shape) < 0.002
    grid = _map(vessels, 1.0, spacing_mm=1.5)
    if not distance_map:
        rough = np.asarray(grid.clearance_mm, float) * rng.uniform(0.5, 1.5, shape)
        grid = dataclasses.replace(grid, clearance_mm=rough.astype(np.float32))
    checker = CurveChecker(grid)
    assert checker.certify[0] > (1.0 if not distance_map else 0.0)
    count = 400
    first, straight = _random_pieces(rng, shape, 1.5, count)
    chains = first[:, None, :]
    answers = checker.valid_each(chains, np.ones(count, np.int64))
    expected = [_whole_curve_verdict(grid, checker, chains[n, :1]) for n in range(count)]
    assert 0.2 < np.mean([bool(v) for v in expected]) < 0.95        # both answers are common
    _agree(answers, expected)
    picks = range(0, count, 7)
    _agree([checker.valid(straight[n]) for n in picks], [_whole_curve_verdict(grid, checker, straight[n:n + 1])
                                                        for n in picks])


def test_the_samples_alone_ablation_answers_as_every_sample_does_and_the_whole_curve_refuses_more(monkeypatch):
    """bench_curve_check.py's control: with ALONG_CURVE off, a chain is valid exactly when every
    sample keeps the radius (scipy lookups); the whole-curve check accepts a subset of those, and
    each chain only it refuses dips under the radius between samples, or within its tolerance."""
    from scipy.ndimage import map_coordinates
    from CatheterRLPlannerLib.space import curves

    rng = np.random.default_rng(77)
    shape = (60, 50, 40)
    grid = _map(rng.random(shape) < 0.002, 1.0, spacing_mm=1.5)
    whole = curves.CurveChecker(grid)
    monkeypatch.setattr(curves, "ALONG_CURVE", False)
    samples_only = curves.CurveChecker(grid)
    assert samples_only.certify[4] == 0.0 and whole.certify[4] == 1.0
    count = 400
    arcs, _ = _random_pieces(rng, shape, 1.5, count)
    ones = np.ones(count, np.int64)
    by_samples = samples_only.valid_each(arcs[:, None, :], ones)
    by_whole = whole.valid_each(arcs[:, None, :], ones)
    expected = np.empty(count, bool)
    for n in range(count):
        points = np.vstack([arcs[n, :3][None], whole.samples_mm(arcs[n:n + 1])])[:, :3] / whole.spacing
        inside = np.all((points >= 0) & (points <= np.asarray(shape) - 1), axis=1)
        values = map_coordinates(np.asarray(grid.clearance_mm, float), points[inside].T, order=1)
        expected[n] = inside.all() and values.min() >= grid.catheter_radius_mm
    np.testing.assert_array_equal(by_samples, expected)
    assert not np.any(by_whole & ~by_samples)
    only_samples = np.flatnonzero(by_samples & ~by_whole)
    assert all(_whole_curve_verdict(grid, whole, arcs[n:n + 1]) is not True for n in only_samples)


@pytest.mark.parametrize("ndim", [2, 3])
def test_the_first_valid_candidate_is_found_as_every_sample_would_find_it(ndim):
    """Chains checked in a row look first where the last one failed (a hint): whatever the hint
    and the order, the answers are those of looking up every sample of every chain."""
    from CatheterRLPlannerLib.space.curves import CurveChecker, hinted_curve_valid, pack_pieces, unit

    rng = np.random.default_rng(5 + ndim)
    shape = (60, 50, 40)[:ndim]
    grid = _map(rng.random(shape) < 0.002, 1.0, spacing_mm=1.5)
    checker = CurveChecker(grid)
    count = 300
    starts = rng.uniform(0, 1, (count, 3)) * np.append(np.asarray(shape) - 1, [0] * (3 - ndim)) * 1.5
    headings = unit(rng.normal(size=(count, 3)) * ([1, 1, 1] if ndim == 3 else [1, 1, 0]))
    bends = unit(np.cross(headings, rng.normal(size=(count, 3)))) if ndim == 3 else \
        np.stack([-headings[:, 1], headings[:, 0], np.zeros(count)], axis=1)
    first = pack_pieces(starts, headings, bends, rng.uniform(0, 0.05, count), rng.uniform(5, 40, count))
    ends, end_headings = advance(first[:, :3], first[:, 3:6], first[:, 6:9], first[:, 9], first[:, 10])
    second = pack_pieces(ends, end_headings, np.zeros((count, 3)), np.zeros(count), rng.uniform(5, 40, count))
    chains = np.stack([first, second], axis=1)
    counts = rng.integers(1, 3, count)
    verdicts = [_whole_curve_verdict(grid, checker, chains[n, :counts[n]]) for n in range(count)]
    assert np.mean([v is None for v in verdicts]) < 0.1
    expected = np.array([bool(checker.valid(chains[n, :counts[n]])) for n in range(count)])
    _agree(expected, verdicts)
    assert 0.2 < expected.mean() < 0.9
    for n in range(count):
        hint = float(rng.choice([-1.0, 0.0, 1.0, rng.uniform()]))
        valid, hint = hinted_curve_valid(checker.free, checker.clearance, checker.spacing, checker.radius_mm,
                                         checker.certify, chains[n], counts[n], checker.step_mm, hint)
        assert valid == expected[n]
        assert 0.0 <= hint <= 1.0 or (expected[n] and hint < 0)
    for _ in range(20):
        order = rng.permutation(count)[:rng.integers(1, 40)]
        valid = [int(i) for i in order if expected[i]]
        assert checker.first_valid(chains, counts, order) == (valid[0] if valid else -1)


def _reference_two_arc_chains(starts, headings, bends, kappas, fractions, straight_fractions, goal, kappa_max):
    """The two- and three-piece chains built with the vectorised closed forms (arc_to_point,
    advance), in the compiled kernel's order (run, state, bend, curvature, fraction)."""
    rows = []
    for run_fraction in straight_fractions:
        for h in range(len(starts)):
            distance = np.linalg.norm(goal - starts[h])
            for b in range(bends.shape[1]):
                for kappa in kappas:
                    if kappa == 0 and b > 0:
                        continue
                    for fraction in fractions:
                        s = fraction * distance
                        first = pack_pieces(starts[h], headings[h], bends[h, b], kappa, s)
                        mid, mid_heading = advance(starts[h][None], headings[h][None], bends[h, b][None],
                                                   np.array([kappa]), np.array([s]))
                        chain = [first]
                        run_end = mid[0]
                        if run_fraction > 0:
                            run = run_fraction * distance
                            chain.append(pack_pieces(mid[0], mid_heading[0], np.zeros(3), 0.0, run))
                            run_end = mid[0] + mid_heading[0] * run
                        arc = arc_to_point(run_end[None], mid_heading, goal)
                        if not (arc["ok"][0] and arc["kappa"][0] <= kappa_max * (1 + 1e-9)):
                            continue
                        chain.append(pack_pieces(run_end, mid_heading[0], arc["bend"][0], arc["kappa"][0],
                                                 arc["length"][0]))
                        rows.append(np.array(chain))
    return rows


@pytest.mark.parametrize("planar", [False, True])
def test_the_compiled_candidate_curves_are_the_closed_forms(planar):
    """The compiled single arcs and two-arc chains are those of the vectorised closed forms, piece
    by piece and in the same order; every one ends on the goal within the limit."""
    from CatheterRLPlannerLib.planning.arcs import _bends_normal_to
    from CatheterRLPlannerLib.space.curves import arcs_around_chord, connection_chains, normal_frame, unit

    rng = np.random.default_rng(11 + planar)
    flat = np.array([1.0, 1.0, 0.0 if planar else 1.0])
    goal = rng.uniform(-40, 40, 3) * flat
    for trial in range(6):
        kappa_max = [0.005, 0.014, 0.03][trial % 3]
        starts = goal + rng.uniform(-60, 60, (5, 3)) * flat
        # Roughly towards the goal, so that many closing arcs exist within the limit.
        headings = unit(unit(goal - starts) + 0.05 * rng.normal(size=(5, 3)) * flat)
        bends = np.ascontiguousarray(_bends_normal_to(headings, 8, planar))
        kappas = np.array([kappa_max, kappa_max / 2, 0.0])
        fractions, runs = np.array([0.15, 0.3, 0.45, 0.6]), np.array([0.0, 0.25])
        chains, counts, lengths, origins = connection_chains(starts, headings, bends, kappas, fractions, runs, goal,
                                                             kappa_max)
        expected = _reference_two_arc_chains(starts, headings, bends, kappas, fractions, runs, goal, kappa_max)
        assert len(expected) == len(chains) > 0
        for chain, count, length, reference in zip(chains, counts, lengths, expected):
            assert count == len(reference)
            np.testing.assert_allclose(chain[:count], reference, atol=1e-9)
            assert not chain[count:].any()
            assert length == pytest.approx(reference[:, 10].sum(), abs=1e-9)
            end = curve_samples(chain, count, 0.5)[-1]
            np.testing.assert_allclose(end, goal, atol=1e-7)
            assert chain[:count, 9].max() <= kappa_max * (1 + 1e-9)
        # Single arcs: the chord, then the arcs at each angle (outer) in each plane (inner).
        start = starts[0]
        chord = goal - start
        u, v = normal_frame(unit(chord)[None])
        arcs = arcs_around_chord(start, goal, kappa_max, 6, 10, planar, u[0], v[0])
        theta_max = math.asin(min(1.0, kappa_max * np.linalg.norm(chord) / 2))
        angles = np.repeat(theta_max * np.arange(1, 7) / 6, 2 if planar else 10)
        if planar:
            side = np.tile([1.0, -1.0], 6)
            across = np.array([-chord[1], chord[0], 0.0]) / np.linalg.norm(chord)
            heads = np.cos(angles)[:, None] * unit(chord) + (np.sin(angles) * side)[:, None] * across
        else:
            psi = np.tile(2 * np.pi * np.arange(10) / 10, 6)
            normal = np.cos(psi)[:, None] * u + np.sin(psi)[:, None] * v
            heads = np.cos(angles)[:, None] * unit(chord) + np.sin(angles)[:, None] * normal
        heads = np.vstack([unit(chord)[None], heads])
        arc = arc_to_point(np.broadcast_to(start, heads.shape), heads, goal)
        keep = arc["ok"] & (arc["kappa"] <= kappa_max * (1 + 1e-9))
        reference = pack_pieces(start, heads, arc["bend"], arc["kappa"], arc["length"])[keep]
        np.testing.assert_allclose(arcs, reference, atol=1e-9)


def test_chained_pieces_keep_the_heading_and_the_largest_curvature():
    start, heading = np.zeros(3), np.array([1.0, 0, 0])
    up, down = np.array([0, 1.0, 0]), np.array([0, -1.0, 0])
    mid, mid_heading = advance(start[None], heading[None], up[None], np.array([0.02]), np.array([30.0]))
    bend = np.cross(np.cross(mid_heading[0], down), mid_heading[0])
    bend /= np.linalg.norm(bend)
    pieces = np.stack([pack_pieces(start, heading, up, 0.02, 30.0),
                       pack_pieces(mid[0], mid_heading[0], bend, 0.01, 40.0)])
    points = curve_samples(pieces, 2, 0.5)
    assert len(points) == 1 + 60 + 80
    # An S-bend: the junction joins the arcs with a common tangent, so no sample bends harder than 0.02.
    assert menger_curvature(points).max() <= 0.02 * (1 + 1e-6)


# --------------------------------------------------------------------------------------------
# The arcs planner
# --------------------------------------------------------------------------------------------
def test_a_free_chord_is_planned_straight_and_a_blocked_one_bends():
    free = np.zeros((120, 60, 60), bool)
    grid = _map(free, 1.0)
    arcs = make_planner("arcs")
    problem = PlanningProblem(grid, (10, 30, 30), (110, 30, 30), device=_device(0.014, grid))
    measured = plan_and_measure(arcs, problem)
    assert measured.result.success and measured.result.stats["shape"] == "straight"
    assert measured.metrics.length_mm == pytest.approx(100.0)
    blocked = free.copy()
    blocked[55:65, 25:35, 25:35] = True                 # a vessel across the chord
    grid = _map(blocked, 1.0)
    problem = PlanningProblem(grid, (10, 30, 30), (110, 30, 30), device=_device(0.014, grid))
    measured = plan_and_measure(make_planner("arcs"), problem)
    assert measured.result.success and measured.result.stats["shape"] != "straight"
    assert measured.metrics.max_curvature_per_mm > 0 and measured.metrics.length_mm > 100.0
    _assert_feasible(measured, grid, 0.014)
    # A rigid needle cannot go round it.
    rigid = plan_and_measure(make_planner("arcs"), PlanningProblem(grid, (10, 30, 30), (110, 30, 30),
                                                                   device=_device(0.0, grid)))
    assert rigid.result.status is PlanStatus.NO_SOLUTION and not rigid.reached


def test_arcs_respect_the_insertion_length_and_the_entry_cone():
    grid = _map(np.zeros((120, 60, 60), bool), 1.0)
    long_way = Device("short", 0.014, 2.0, max_length_mm=80.0)
    result = make_planner("arcs").solve(PlanningProblem(grid, (10, 30, 30), (110, 30, 30), device=long_way))
    assert result.status is PlanStatus.NO_SOLUTION
    # A brain mask whose inward normal at the entry is +i: a straight entry to a target straight
    # ahead is inside a 10-degree cone, one to a target 60 degrees off is not reachable straight.
    outside = np.zeros((120, 60, 60), bool)
    outside[:5] = True
    empty = np.zeros_like(outside)
    matrix = np.eye(4)
    grid = assemble_grid({"outside_brain": outside, "vessels": empty, "cst": empty}, None, matrix, 1.0, {},
                         entry_min_height_mm=None)
    cone = Device("cone", 0.0, 2.0, max_entry_angle_deg=10.0)
    ahead = make_planner("arcs").solve(PlanningProblem(grid, (8, 30, 30), (60, 30, 30), device=cone))
    assert ahead.success
    aside = make_planner("arcs").solve(PlanningProblem(grid, (8, 30, 30), (30, 30 + 38, 30), device=cone)) \
        if False else make_planner("arcs").solve(PlanningProblem(grid, (8, 10, 30), (30, 48, 30), device=cone))
    assert aside.status is PlanStatus.NO_SOLUTION


# --------------------------------------------------------------------------------------------
# The lattice planner (the oracle)
# --------------------------------------------------------------------------------------------
def _s_maze():
    """Two walls with gaps on opposite sides: only an S-shaped curve passes both."""
    vessels = np.zeros((160, 80), bool)
    vessels[48:52, :] = True
    vessels[48:52, 8:25] = False
    vessels[108:112, :] = True
    vessels[108:112, 56:73] = False
    return _map(vessels, 1.0)


def test_the_lattice_solves_a_maze_no_single_arc_can():
    grid = _s_maze()
    device = _device(0.05, grid)
    problem = PlanningProblem(grid, (5, 40), (155, 40), device=device, budget_s=30.0)
    single = make_planner("arcs", two_arcs=False).solve(problem)
    assert single.status is PlanStatus.NO_SOLUTION
    lattice = make_planner("lattice", seed_with_arcs=False)
    measured = plan_and_measure(lattice, problem)
    assert measured.result.success, measured.result.reason
    _assert_feasible(measured, grid, 0.05)
    points = grid.ras_to_index_points(measured.trajectory_ras)
    crossing_first = points[np.argmin(np.abs(points[:, 0] - 50))]
    crossing_second = points[np.argmin(np.abs(points[:, 0] - 110))]
    assert 8 <= crossing_first[1] <= 24 and 56 <= crossing_second[1] <= 72


def test_two_arc_curves_alone_give_the_whole_familys_plan_where_single_arcs_fail():
    """The access map's last stage leaves out the single arcs the stage before found blocked."""
    vessels = np.zeros((120, 60), bool)
    vessels[38:42, :] = True                            # two walls with gaps on either side of the chord:
    vessels[38:42, 34:44] = False                       # one arc keeps to one side, so it cannot pass both
    vessels[78:82, :] = True
    vessels[78:82, 16:26] = False
    grid = _map(vessels, 1.0)
    problem = PlanningProblem(grid, (10, 30), (110, 30), device=_device(0.03, grid))
    assert make_planner("arcs", two_arcs=False).solve(problem).status is PlanStatus.NO_SOLUTION
    whole = make_planner("arcs").solve(problem)
    two_only = make_planner("arcs", single_arcs=False).solve(problem)
    assert whole.success and two_only.success and whole.stats["shape"] in ("two_arcs", "arc_straight_arc")
    np.testing.assert_array_equal(whole.trajectory_ras, two_only.trajectory_ras)
    # On a free chord the two-piece family still holds the straight line (a straight first piece
    # along the chord, then a closing arc of zero curvature); a rigid needle has no two-piece curve.
    open_grid = _map(np.zeros((120, 60, 60), bool), 1.0)
    open_problem = PlanningProblem(open_grid, (10, 30, 30), (110, 30, 30), device=_device(0.03, open_grid))
    assert make_planner("arcs").solve(open_problem).stats["shape"] == "straight"
    two_only = make_planner("arcs", single_arcs=False).solve(open_problem)
    assert two_only.stats["shape"] == "two_arcs" and two_only.stats["length_mm"] == pytest.approx(100.0)
    rigid = PlanningProblem(open_grid, (10, 30, 30), (110, 30, 30), device=_device(0.0, open_grid))
    assert make_planner("arcs", single_arcs=False).solve(rigid).status is PlanStatus.NO_SOLUTION
    with pytest.raises(PlannerInputError, match="no candidate"):
        make_planner("arcs", single_arcs=False, two_arcs=False)


def test_the_lattice_proves_a_sealed_target_and_a_hairpin_infeasible():
    vessels = np.zeros((100, 100), bool)
    ii, jj = np.indices(vessels.shape)
    ring = np.hypot(ii - 70, jj - 50)
    vessels |= (ring >= 8) & (ring <= 11)
    grid = _map(vessels, 1.0)
    problem = PlanningProblem(grid, (10, 50), (70, 50), device=_device(0.02, grid), budget_s=60.0)
    result = make_planner("lattice", max_length_ratio=None).solve(problem)
    assert result.status is PlanStatus.UNREACHABLE and result.stats["proven"]
    # A hairpin: the target sits at the end of a 10 mm wide pocket that opens away from the entry.
    # A grid path turns into it; a catheter bending at most 1/50 mm^-1 cannot.
    vessels = np.zeros((100, 100), bool)
    vessels[40:44, 20:90] = True              # the pocket's near wall, between entry and target
    vessels[40:80, 86:90] = True              # its closed end
    vessels[56:60, 20:90] = True              # its far wall
    grid = _map(vessels, 1.0)
    problem = PlanningProblem(grid, (20, 50), (50, 80), device=_device(0.02, grid), budget_s=60.0)
    assert make_planner("astar").solve(problem).success
    result = make_planner("lattice", max_length_ratio=None).solve(problem)
    assert result.status is PlanStatus.UNREACHABLE and result.stats["proven"], result.reason
    # With a tight enough bend it turns in.
    tight = PlanningProblem(grid, (20, 50), (50, 80), device=_device(0.25, grid), budget_s=60.0)
    measured = plan_and_measure(make_planner("lattice", max_length_ratio=None, primitive_mm=2.0), tight)
    assert measured.result.success, measured.result.reason
    _assert_feasible(measured, grid, 0.25)


@pytest.mark.parametrize("ndim, seed", [(2, 1), (2, 2), (3, 3), (3, 4)])
def test_the_lattice_is_never_longer_than_arcs(ndim, seed):
    grid = synthetic_map((64,) * ndim if ndim == 2 else (40,) * 3, seed, obstacle_fraction=0.12,
                         catheter_radius_mm=0.5)
    device = _device(0.05, grid)
    rng = np.random.default_rng(seed)
    free = np.argwhere(grid.free)
    both = 0
    for _ in range(12):
        entry, target = (tuple(int(v) for v in free[rng.integers(len(free))]) for _ in range(2))
        if np.linalg.norm(np.subtract(entry, target)) < 10:
            continue
        problem = PlanningProblem(grid, entry, target, device=device, budget_s=5.0)
        # The oracle's promise is on the clearance map the searches read; the measurement's exact
        # margin check, which may plan again, comes after (test_exact_margin).
        arcs, lattice = (make_planner(name).solve(problem) for name in ("arcs", "lattice"))
        if arcs.success:
            assert lattice.success
            assert _length_mm(lattice.trajectory_ras) <= _length_mm(arcs.trajectory_ras) + 1e-6
            both += 1
        for name in ("arcs", "lattice"):
            measured = plan_and_measure(make_planner(name), problem)
            if measured.result.success:
                _assert_feasible(measured, grid, 0.05)
    assert both >= 2


def _length_mm(points_ras) -> float:
    return float(np.linalg.norm(np.diff(np.asarray(points_ras, float), axis=0), axis=1).sum())


def test_every_success_of_every_planner_is_feasible_under_the_metrics():
    grid = synthetic_map((48, 48, 48), 7, obstacle_fraction=0.1, catheter_radius_mm=0.5)
    device = _device(0.05, grid)
    rng = np.random.default_rng(7)
    free = np.argwhere(grid.free)
    seen = {name: {"success": 0, "reached": 0} for name in ("arcs", "lattice", "astar", "rrtstar", "ga3c")}
    planners = {name: make_planner(name) for name in seen}
    for index in range(6):
        entry, target = (tuple(int(v) for v in free[rng.integers(len(free))]) for _ in range(2))
        for name, planner in planners.items():
            problem = PlanningProblem(grid, entry, target, device=device, max_iterations=2000 if name == "rrtstar"
                                      else None, seed=index, budget_s=2.0 if name == "lattice" else None)
            measured = plan_and_measure(planner, problem)
            seen[name]["reached"] += measured.reached
            if measured.result.success:
                seen[name]["success"] += 1
                independent = trajectory_metrics(measured.trajectory_ras, grid, device.kappa_max_per_mm)
                assert independent.feasible
                assert independent.max_curvature_per_mm <= device.kappa_max_per_mm * (1 + 1e-6) + 1e-7
                assert independent.min_clearance_mm >= grid.catheter_radius_mm - 1e-6
            elif measured.reached:
                assert measured.result.status is PlanStatus.INFEASIBLE
                assert not measured.metrics.feasible and "infeasible" in measured.result.reason
    assert seen["lattice"]["success"] >= 3


def test_an_infeasible_grid_path_is_reached_but_no_success():
    vessels = np.zeros((60, 60), bool)
    vessels[28:32, 0:45] = True              # a wall the path must turn sharply round
    grid = _map(vessels, 0.5)
    problem = PlanningProblem(grid, (10, 10), (50, 10), device=_device(0.014, grid))
    measured = plan_and_measure(make_planner("astar"), problem)
    assert measured.reached and not measured.result.success
    assert measured.result.status is PlanStatus.INFEASIBLE and "curvature" in measured.result.reason
    record = measured.record()
    assert record["reached"] and not record["success"] and record["feasible"] is False


# --------------------------------------------------------------------------------------------
# Devices
# --------------------------------------------------------------------------------------------
def test_the_presets_load():
    assert {"eden2020", "unc100", "rigid"} <= set(device_names())
    eden = load_device("eden2020")
    assert (eden.kappa_max_per_mm, eden.diameter_mm) == (0.014, 2.5)
    unc = load_device("unc100")
    assert unc.min_bend_radius_mm == pytest.approx(100.0) and unc.diameter_mm == 2.0
    assert unc.max_length_mm == 150.0 and unc.max_entry_angle_deg == 90.0
    rigid = load_device("rigid")
    assert rigid.kappa_max_per_mm == 0 and not rigid.steerable and rigid.min_bend_radius_mm == math.inf
    assert load_device().name == "eden2020"
    assert eden.with_overrides(kappa_max_per_mm=0.02).kappa_max_per_mm == 0.02


@pytest.mark.parametrize("payload, message", [
    ({"name": "x", "kappa_max_per_mm": -0.1, "diameter_mm": 2}, "kappa_max"),
    ({"name": "x", "kappa_max_per_mm": float("nan"), "diameter_mm": 2}, "finite"),
    ({"name": "x", "kappa_max_per_mm": 0.01}, "lacks diameter_mm"),
    ({"name": "x", "kappa_max": 0.01, "kappa_max_per_mm": 0.01, "diameter_mm": 2}, "unknown keys kappa_max"),
    ({"name": "x", "kappa_max_per_mm": "0.01", "diameter_mm": 2}, "finite number"),
    ({"name": "x", "kappa_max_per_mm": 0.01, "diameter_mm": 2, "max_entry_angle_deg": 0}, "entry angle"),
    ([1, 2], "JSON object"),
])
def test_bad_devices_fail_clearly(payload, message):
    with pytest.raises(PlannerInputError, match=message):
        device_from_dict(payload)


def test_bad_device_files_and_names_fail_clearly(tmp_path):
    with pytest.raises(PlannerInputError, match="unknown device 'nope'; the presets are"):
        load_device("nope")
    broken = tmp_path / "broken.json"
    broken.write_text("{not json", encoding="utf-8")
    with pytest.raises(InputReadError, match="not valid JSON"):
        load_device(broken)
    with pytest.raises(InputReadError, match="does not exist"):
        load_device(tmp_path / "missing.json")
    nan = tmp_path / "nan.json"
    nan.write_text('{"name": "n", "kappa_max_per_mm": NaN, "diameter_mm": 2}', encoding="utf-8")
    with pytest.raises(PlannerInputError, match="finite"):
        load_device(nan)


def test_a_grid_is_remargined_for_another_diameter_as_if_built_for_it():
    grid_thin = synthetic_map((50, 50, 50), 11, catheter_radius_mm=0.5)
    thick = synthetic_map((50, 50, 50), 11, catheter_radius_mm=1.5)
    remargined = grid_thin.with_catheter_radius(1.5)
    np.testing.assert_array_equal(remargined.occupancy, thick.occupancy)
    np.testing.assert_array_equal(remargined.masks["margin"], thick.masks["margin"])
    np.testing.assert_array_equal(remargined.masks["entry"], thick.masks["entry"])
    np.testing.assert_array_equal(remargined.masks["target"], thick.masks["target"])
    assert grid_thin.with_catheter_radius(0.5) is grid_thin
    with pytest.raises(EmptyMaskError, match="leaves no free voxel"):
        grid_thin.with_catheter_radius(40.0)


def test_a_problem_refuses_a_device_the_grid_was_not_margined_for():
    grid = synthetic_map((30, 30), 1, catheter_radius_mm=0.5)
    free = [tuple(int(v) for v in c) for c in np.argwhere(grid.free)[[0, -1]]]
    with pytest.raises(PlannerInputError, match="re-margin"):
        PlanningProblem(grid, free[0], free[1], device=load_device("eden2020")).validate()


# --------------------------------------------------------------------------------------------
# The CLI
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("planner", ["lattice", "arcs", "astar", "rrtstar"])
def test_plan_json_prints_the_measured_curve_for_every_planner(open_grid_dir, capsys, planner):
    folder, grid = open_grid_dir
    code = main(["plan", "--entry-anywhere", "--grid", str(folder), "--planner", planner, "--entry", ras_text(grid, (5, 20, 20)),
                 "--target", ras_text(grid, (55, 20, 20)), "--json"] + (["--iterations", "2000"] if planner == "rrtstar"
                                                                    else []))
    result = json.loads(capsys.readouterr().out)
    assert code == (0 if result["success"] else 1)
    assert result["device"]["name"] == "eden2020" and result["device"]["diameter_mm"] == 2.5
    curve = result["trajectory_ras"] if result["success"] else result["best_infeasible"]
    assert curve is not None and result["reached"]
    steps = np.linalg.norm(np.diff(np.asarray(curve), axis=0), axis=1)
    assert steps.max() <= 1.0 + 1e-3
    np.testing.assert_allclose(curve[0], result["waypoints_ras"][0], atol=1e-3)
    if planner in ("lattice", "arcs"):
        assert result["success"] and result["feasible"]
        assert result["max_curvature_per_mm"] <= 0.014 * (1 + 1e-6)
    elif not result["success"]:
        assert result["status"] == "infeasible" and result["trajectory_ras"] is None


def test_plan_device_flags(open_grid_dir, capsys, tmp_path):
    folder, grid = open_grid_dir
    args = ["plan", "--entry-anywhere", "--grid", str(folder), "--planner", "arcs", "--entry", ras_text(grid, (5, 20, 20)),
            "--target", ras_text(grid, (55, 20, 20)), "--json"]
    assert main(args + ["--device", "unc100"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["device"]["name"] == "unc100" and result["device"]["diameter_mm"] == 2.0
    assert main(args + ["--device", "rigid"]) == 1
    result = json.loads(capsys.readouterr().out)
    assert result["status"] == "no_solution" and not result["reached"]
    custom = tmp_path / "mine.json"
    custom.write_text(json.dumps({"name": "mine", "kappa_max_per_mm": 0.03, "diameter_mm": 1.0}), encoding="utf-8")
    assert main(args + ["--device", str(custom), "--kappa-max", "0.02"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["device"]["kappa_max_per_mm"] == 0.02 and result["device"]["diameter_mm"] == 1.0


@pytest.mark.parametrize("flags, message", [
    (["--kappa-max", "-0.01"], "kappa_max must be in"),
    (["--kappa-max", "nan"], "finite"),
    (["--catheter-diameter", "25"], "diameter must be in [0, 20] mm"),
    (["--device", "nope"], "unknown device 'nope'"),
])
def test_bad_device_input_is_one_line_exit_2_and_writes_nothing(open_grid_dir, tmp_path, capsys, flags, message):
    folder, grid = open_grid_dir
    out = tmp_path / "curve.mrk.json"
    code = main(["plan", "--entry-anywhere", "--grid", str(folder), "--entry", ras_text(grid, (5, 20, 20)), "--target",
                 ras_text(grid, (55, 20, 20)), "--out", str(out)] + flags)
    captured = capsys.readouterr()
    assert code == 2 and captured.out == ""
    assert len(captured.err.strip().splitlines()) == 1 and message in captured.err
    assert not out.exists()


def test_a_diameter_that_leaves_no_free_space_is_one_line_exit_2(tmp_path, capsys):
    outside = np.ones((16, 16, 16), bool)
    outside[2:14, 2:14, 2:14] = False
    empty = np.zeros_like(outside)
    grid = assemble_grid({"outside_brain": outside, "vessels": empty, "cst": empty}, None, np.eye(4), 0.5, {},
                         entry_min_height_mm=None)
    save_grid(grid, tmp_path / "grid")
    out = tmp_path / "curve.mrk.json"
    code = main(["plan", "--entry-anywhere", "--grid", str(tmp_path / "grid"), "--entry", ras_text(grid, (5, 8, 8)), "--target",
                 ras_text(grid, (10, 8, 8)), "--catheter-diameter", "16", "--out", str(out)])
    captured = capsys.readouterr()
    assert code == 2 and captured.out == "" and "leaves no free voxel" in captured.err
    assert len(captured.err.strip().splitlines()) == 1 and not out.exists()


@pytest.mark.parametrize("command", [["evaluate", "--dim", "2"], ["demo"]])
def test_evaluate_and_demo_refuse_a_bad_device_before_writing(tmp_path, capsys, command):
    out = tmp_path / "out"
    code = main(command + ["--out", str(out), "--kappa-max", "-1"])
    captured = capsys.readouterr()
    assert code == 2 and "kappa_max" in captured.err and len(captured.err.strip().splitlines()) == 1
    assert not out.exists()


def _brute_force_single_arc(grid, entry, target, kappa, levels=200):
    """Any straight line or single arc entry -> target within kappa keeping the clearance with 0.1 mm to
    spare, looked up every 0.05 mm (2D, numpy only): the spare covers what the whole-curve check may
    refuse between lookups."""
    a = grid.index_to_ras_points(np.asarray(entry, float)[None])[0]
    b = grid.index_to_ras_points(np.asarray(target, float)[None])[0]
    chord = b - a
    distance = np.linalg.norm(chord)
    c = chord / distance
    normal_2d = np.array([-c[1], c[0], 0.0])
    radius = grid.catheter_radius_mm
    line = a + np.linspace(0, 1, int(distance / 0.05) + 2)[:, None] * chord
    if clearance_along(grid, line).min() >= radius + 0.1:
        return True
    theta_max = math.asin(min(1.0, kappa * distance / 2))
    for theta in theta_max * np.arange(1, levels + 1) / levels:
        r = distance / (2 * math.sin(theta))
        s = np.linspace(0, 2 * theta * r, int(2 * theta * r / 0.05) + 2)
        for n in (normal_2d, -normal_2d):
            t = math.cos(theta) * c - math.sin(theta) * n
            bend = math.sin(theta) * c + math.cos(theta) * n
            points = a + np.outer(r * np.sin(s / r), t) + np.outer(r * (1 - np.cos(s / r)), bend)
            if clearance_along(grid, points).min() >= radius + 0.1:
                return True
    return False


def test_arcs_solve_every_pair_a_brute_force_single_arc_solves():
    grid = synthetic_map((90, 90), 5, obstacle_fraction=0.15, catheter_radius_mm=0.5)
    device = _device(0.03, grid)
    rng = np.random.default_rng(5)
    free = np.argwhere(grid.free)
    arcs = make_planner("arcs")
    brute_solved = 0
    for _ in range(40):
        entry, target = (tuple(int(v) for v in free[rng.integers(len(free))]) for _ in range(2))
        if np.linalg.norm(np.subtract(entry, target)) < 5:
            continue
        if _brute_force_single_arc(grid, entry, target, 0.03):
            brute_solved += 1
            assert arcs.solve(PlanningProblem(grid, entry, target, device=device)).success, (entry, target)
    assert brute_solved >= 8
