"""A device whose curvature changes at a bounded rate: the metric, ramped chains, the planners and the export.

The rate is checked here by a finite difference that does not share code with the library's: the
discrete curvature vector from the turn of consecutive chords (not the circles through three
samples), differenced per mm of arc.
"""

import json
import math

import numpy as np
import pytest

from CatheterRLPlannerLib.anatomy.grid import assemble_grid
from CatheterRLPlannerLib.anatomy.grid_io import save_grid
from CatheterRLPlannerLib.cli import main
from CatheterRLPlannerLib.device import default_device, load_device
from CatheterRLPlannerLib.errors import PlannerInputError
from CatheterRLPlannerLib.planning import PlanningProblem, make_planner
from CatheterRLPlannerLib.planning.lattice import LatticePlanner
from CatheterRLPlannerLib.planning.measure import plan_and_measure
from CatheterRLPlannerLib.space.curves import connection_piece, curve_samples, piece_heading, piece_point
from CatheterRLPlannerLib.space.ramps import ramp
from CatheterRLPlannerLib.steering import integrate_profile, steering_plan
from CatheterRLPlannerLib.trajectory import menger_curvature, trajectory_metrics

RATE = 0.0014          # 0 to the default kappa_max (0.014 1/mm) in 10 mm
KAPPA = 0.014
ENTRY, TARGET = (5, 20, 20), (52, 31, 14)


def chord_turn_rates(points, from_straight=True):
    """|dk/ds| by the turn of consecutive unit chords: k_i = (T_i - T_(i-1)) / mean chord length."""
    chords = np.diff(points, axis=0)
    lengths = np.linalg.norm(chords, axis=1)
    tangents = chords / lengths[:, None]
    vectors = (tangents[1:] - tangents[:-1]) / (0.5 * (lengths[1:] + lengths[:-1]))[:, None]
    if from_straight:
        vectors = np.vstack([np.zeros((1, 3)), vectors])
        gaps = lengths[:len(vectors) - 1]
    else:
        gaps = 0.5 * (lengths[1:-1] + lengths[2:])
    return np.linalg.norm(np.diff(vectors, axis=0), axis=1) / gaps


def g1_chain(start, heading, bend, first_mm, goal):
    """A full-curvature arc of ``first_mm`` then the one arc to ``goal``: a curvature jump at the
    entry and at the joint."""
    first = np.zeros(11)
    first[:3], first[3:6], first[6:9], first[9], first[10] = start, heading, bend, KAPPA, first_mm
    end, end_heading = np.empty(3), np.empty(3)
    piece_point(first, first_mm, end)
    piece_heading(first, first_mm, end_heading)
    second = np.zeros(11)
    assert connection_piece(end, end_heading, np.asarray(goal, float), KAPPA, second)
    return np.vstack([first, second])


def empty_grid(shape=(60, 40, 40), spacing=1.0, block=False):
    free = np.zeros(shape, bool)
    vessels = free.copy()
    if block:               # a vessel on the straight line from ENTRY to TARGET: the curve must bend round it
        vessels[26:31, 23:28, 15:19] = True
    # Margined for the default catheter (2.5 mm, radius 1.25 mm).
    return assemble_grid({"outside_brain": free, "vessels": vessels, "cst": free}, None, np.diag([spacing] * 3 + [1.0]),
                         1.25, {})


def rate_device(rate=RATE, straight=0.0):
    device = default_device().with_overrides(max_curvature_rate_per_mm2=rate)
    return device if straight == 0 else type(device)(**{**device.to_dict(), "straight_entry_mm": straight})


def test_a_curvature_jump_is_infeasible_under_a_finite_rate_and_feasible_with_an_infinite_one():
    chain = g1_chain(np.array([5.0, 20, 20]), np.array([1.0, 0, 0]), np.array([0.0, 1, 0]), 20.0, (50.0, 27.0, 23.0))
    points = curve_samples(chain, 2, 0.5)
    grid = empty_grid()
    jumping = trajectory_metrics(points, grid, KAPPA, rate_limit_per_mm2=None)
    assert jumping.feasible and jumping.curvature_rate_limit_per_mm2 is None
    bounded = trajectory_metrics(points, grid, KAPPA, rate_limit_per_mm2=RATE)
    assert not bounded.feasible and bounded.collision_free
    failure = bounded.constraint_failure(grid.catheter_radius_mm)
    assert "curvature rate" in failure and "0.0014 1/mm^2" in failure
    assert chord_turn_rates(points).max() > 10 * RATE         # the independent check sees the jump too


@pytest.mark.parametrize("planar", [False, True])
def test_a_ramped_chain_ends_on_the_goal_within_both_limits(planar):
    start, heading = np.array([5.0, 20, 20 if not planar else 0]), np.array([1.0, 0, 0])
    goal = np.array([55.0, 27.0, 24.0 if not planar else 0.0])
    chain = g1_chain(start, heading, np.array([0.0, 1, 0]), 20.0, goal)
    ramped = ramp(chain, goal, rate_device(), planar)
    assert ramped is not None
    points = curve_samples(ramped, len(ramped), 0.5)
    assert np.linalg.norm(points[-1] - goal) < 1e-5
    np.testing.assert_allclose(points[0], start, atol=1e-12)
    np.testing.assert_allclose(ramped[0, 3:6], heading, atol=1e-12)      # the insertion heading is kept
    assert chord_turn_rates(points).max() <= RATE * 1.01
    assert menger_curvature(points).max() <= KAPPA * (1 + 1e-6)
    if planar:
        assert np.abs(points[:, 2]).max() == 0.0
    # The ramps stay close to the chain they smooth (the entry's ramp cannot be centred: about 2 mm).
    dense = curve_samples(chain, 2, 0.1)
    gaps = np.min(np.linalg.norm(points[:, None] - dense[None], axis=2), axis=1)
    assert gaps.max() < 3.0


def test_without_a_rate_a_ramp_gives_the_chain_back():
    goal = np.array([55.0, 27.0, 24.0])
    chain = g1_chain(np.array([5.0, 20, 20]), np.array([1.0, 0, 0]), np.array([0.0, 1, 0]), 20.0, goal)
    same = ramp(chain, goal, default_device(), planar=False)
    np.testing.assert_allclose(curve_samples(same, len(same), 0.5), curve_samples(chain, 2, 0.5), atol=1e-6)


def test_a_straight_entry_is_straight():
    goal = np.array([55.0, 30.0, 20.0])
    piece = np.zeros(11)
    assert connection_piece(np.array([5.0, 20, 20]), np.array([1.0, 0, 0]), goal, KAPPA, piece)
    ramped = ramp(piece[None], goal, rate_device(straight=8.0), planar=False)
    points = curve_samples(ramped, len(ramped), 0.5)
    depth = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    inside = depth[2:] <= 8.0
    assert inside.sum() >= 14 and menger_curvature(points)[inside].max() < 1e-9
    assert menger_curvature(points)[depth[1:-1] > 12.0].min() > 0
    metrics = trajectory_metrics(points, empty_grid(), KAPPA, rate_limit_per_mm2=RATE, straight_entry_mm=8.0)
    assert metrics.feasible and metrics.straight_entry_kept
    bent = trajectory_metrics(curve_samples(piece[None], 1, 0.5), empty_grid(), KAPPA, straight_entry_mm=8.0)
    assert not bent.feasible and "straight entry" in bent.constraint_failure(1.25)


@pytest.mark.parametrize("seeded", [True, False])
def test_the_lattice_plans_with_curvature_states_under_a_rate(seeded):
    """Unseeded, the path is the search's own: its primitives ramp the curvature the states carry."""
    grid = empty_grid(block=True)
    measured = plan_and_measure(LatticePlanner(seed_with_arcs=seeded),
                                PlanningProblem(grid, ENTRY, TARGET, device=rate_device(), budget_s=20,
                                                objective="shortest"))
    assert measured.result.success, measured.result.reason
    points = measured.trajectory_ras
    assert np.linalg.norm(points[-1] - grid.index_to_ras_points(np.array(TARGET, float))) < 1e-4
    assert chord_turn_rates(points).max() <= RATE * 1.01
    assert measured.metrics.max_curvature_per_mm <= KAPPA * (1 + 1e-6)
    if not seeded:                      # no arcs curve to fall back on: the path is the search's
        assert measured.result.stats["seed_length_mm"] is None and measured.result.stats["nodes"] > 1
    profile = measured.result.stats["curvature_profile"]
    assert profile["depth_mm"][0] == 0 and profile["k1_per_mm"][0] == 0 and profile["k2_per_mm"][0] == 0
    assert np.isclose(profile["depth_mm"][-1], measured.metrics.length_mm, atol=1e-6)


def test_the_lattice_proves_a_sealed_target_unreachable_under_a_rate():
    shape = (40, 30, 30)
    free = np.zeros(shape, bool)
    vessels = free.copy()
    vessels[28:36, 10:20, 10:20] = True
    vessels[29:35, 11:19, 11:19] = False                  # a sealed pocket round the target
    grid = assemble_grid({"outside_brain": free, "vessels": vessels, "cst": free}, None, np.eye(4), 1.25, {})
    measured = plan_and_measure(make_planner("lattice"), PlanningProblem(grid, (5, 15, 15), (32, 15, 15),
                                                                       device=rate_device(), budget_s=20))
    assert measured.result.status.value == "unreachable" and measured.result.stats["proven"]
    assert "ramps" in measured.result.reason


def test_arcs_successes_keep_the_rate_and_reach_the_target():
    grid = empty_grid(block=True)
    entry, target = ENTRY, TARGET
    device = rate_device()
    name = "arcs"
    measured = plan_and_measure(make_planner(name), PlanningProblem(grid, entry, target, device=device, seed=0))
    assert measured.result.success, measured.result.reason
    points = measured.trajectory_ras
    np.testing.assert_allclose(points[0], grid.index_to_ras_points(np.array(entry, float)), atol=1e-9)
    assert np.linalg.norm(points[-1] - grid.index_to_ras_points(np.array(target, float))) < 1e-4
    assert chord_turn_rates(points).max() <= RATE * 1.01
    assert measured.metrics.max_curvature_rate_per_mm2 <= RATE * (1 + 1e-3)
    # The same problem without the rate bound plans today's G1 curve, whose curvature jumps.
    free = plan_and_measure(make_planner(name), PlanningProblem(grid, entry, target, seed=0))
    assert free.result.success and chord_turn_rates(free.trajectory_ras).max() > 2 * RATE


def test_the_profile_reintegrates_to_the_planned_curve():
    grid = empty_grid(block=True)
    device = rate_device()
    measured = plan_and_measure(make_planner("arcs"), PlanningProblem(grid, ENTRY, TARGET, device=device))
    assert measured.result.success and measured.metrics.max_curvature_per_mm > 0.003
    points = measured.trajectory_ras
    stats = measured.result.stats
    plan = steering_plan(points, device, insertion_ras=stats["insertion_direction_ras"],
                         curvature_profile=stats["curvature_profile"])
    profile = plan["profile"]
    assert profile[0]["depth_mm"] == 0 and profile[0]["curvature_per_mm"] == 0
    assert plan["profile_max_curvature_rate_per_mm2"] <= RATE * (1 + 1e-9)
    assert max(knot["curvature_per_mm"] for knot in profile) <= KAPPA * (1 + 1e-9)
    back = integrate_profile(plan, step_mm=0.05)
    depth = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    back_depth = np.linspace(0.0, profile[-1]["depth_mm"], len(back))
    along = np.column_stack([np.interp(depth, back_depth, back[:, axis]) for axis in range(3)])
    assert np.linalg.norm(along - points, axis=1).max() < 0.5
    assert np.linalg.norm(back[-1] - points[-1]) < 0.05
    with pytest.raises(PlannerInputError, match="no curvature profile"):
        integrate_profile(steering_plan(points, default_device()))


def test_device_rate_values_are_checked():
    device = default_device()
    for bad in (-0.001, 0.0, float("nan"), 2.0):
        with pytest.raises(PlannerInputError):
            device.with_overrides(max_curvature_rate_per_mm2=bad)
    with pytest.raises(PlannerInputError, match="rigid"):
        load_device("rigid").with_overrides(max_curvature_rate_per_mm2=RATE)
    assert device.with_overrides(max_curvature_rate_per_mm2=math.inf) is device
    assert rate_device().with_overrides(max_curvature_rate_per_mm2=math.inf).max_curvature_rate_per_mm2 is None


@pytest.fixture
def grid_dir(tmp_path):
    save_grid(empty_grid(block=True), tmp_path / "grid")
    return tmp_path / "grid"


def point(cell):
    return ",".join(f"{v:g}" for v in cell)


@pytest.mark.parametrize("extra, message", [
    (["--max-curvature-rate", "-1"], "curvature rate bound must be in"),
    (["--max-curvature-rate", "nan"], "finite number"),
    (["--device", "rigid", "--max-curvature-rate", "0.001"], "rigid device"),
    (["--planner", "ga3c", "--model", "STEERING", "--max-curvature-rate", "0.0014"], "curvature may jump"),
    (["--planner", "ga3c", "--max-curvature-rate", "0.02"], "trained for curvature rates 0.0005 to 0.005"),
])
def test_bad_rates_are_one_line_exit_2(grid_dir, tmp_path, capsys, extra, message):
    from CatheterRLPlannerLib.model.model_io import default_model_path

    out = tmp_path / "plan.mrk.json"
    # A model trained without rates, asked to plan with one (the shipped steering model of curvature jumps).
    extra = [str(default_model_path(3, "steer")) if value == "STEERING" else value for value in extra]
    code = main(["plan", "--entry-anywhere", "--grid", str(grid_dir), "--entry", point(ENTRY),
                 "--target", point(TARGET), "--out", str(out), *extra])
    err = capsys.readouterr().err
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()


def test_plan_with_a_rate_exports_a_profile(grid_dir, tmp_path, capsys):
    steering = tmp_path / "steer.json"
    code = main(["plan", "--entry-anywhere", "--grid", str(grid_dir), "--planner", "arcs", "--entry", point(ENTRY),
                 "--target", point(TARGET), "--max-curvature-rate", "0.0014", "--out-steering", str(steering),
                 "--json"])
    payload = json.loads(capsys.readouterr().out)
    assert code == 0 and payload["success"]
    assert payload["max_curvature_rate_per_mm2"] <= RATE * (1 + 1e-3)
    assert payload["device"]["max_curvature_rate_per_mm2"] == RATE
    plan = json.loads(steering.read_text())
    assert plan["profile"][0]["curvature_per_mm"] == 0 and plan["profile_max_curvature_rate_per_mm2"] <= RATE * 1.01
