"""GA3C for a device whose curvature ramps at a bounded rate: the policy steers the curvature (planning.ga3c_ramped).

The rate is checked by the chord-turn finite difference of test_curvature_rate, which shares no
code with the library's metric.
"""

import numpy as np
import pytest

from CatheterRLPlannerLib.cli import main
from CatheterRLPlannerLib.errors import PlannerInputError
from CatheterRLPlannerLib.planning import PlanningProblem, make_planner
from CatheterRLPlannerLib.planning.measure import plan_and_measure
from CatheterRLPlannerLib.steering import integrate_profile, steering_plan

from test_curvature_rate import ENTRY, KAPPA, RATE, TARGET, chord_turn_rates, empty_grid, rate_device

RATES = (0.0005, 0.005)


def _full_bend(ndim):
    """The index of a full bend (towards -j in 3D, away from the block of empty_grid; right in 2D)."""
    from CatheterRLPlannerLib.rl.env_base import steering_actions

    fractions, axes = steering_actions(ndim, (0.5, 1.0))
    return int(np.flatnonzero((fractions == 1.0) & (axes[:, 1 if ndim == 3 else 0] < 0))[0])


def _checked(measured, grid, device):
    """A success that reaches the target keeping both limits, with a profile that re-integrates to it."""
    assert measured.result.success, measured.result.reason
    points = measured.trajectory_ras
    np.testing.assert_allclose(points[0], grid.index_to_ras_points(np.array(ENTRY, float)), atol=1e-9)
    assert np.linalg.norm(points[-1] - grid.index_to_ras_points(np.array(TARGET, float))) < 1e-4
    assert chord_turn_rates(points).max() <= device.rate_per_mm2 * 1.01
    assert measured.metrics.feasible and measured.metrics.max_curvature_per_mm <= KAPPA * (1 + 1e-6)
    stats = measured.result.stats
    plan = steering_plan(points, device, insertion_ras=stats["insertion_direction_ras"],
                         curvature_profile=stats["curvature_profile"])
    back = integrate_profile(plan, step_mm=0.05)
    depth = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    back_depth = np.linspace(0.0, plan["profile"][-1]["depth_mm"], len(back))
    along = np.column_stack([np.interp(depth, back_depth, back[:, axis]) for axis in range(3)])
    assert np.linalg.norm(along - points, axis=1).max() < 0.5
    return stats


@pytest.mark.parametrize("action", ["straight", "bend"])
def test_a_ramped_model_plans_feasible_paths_whose_profile_is_exact(tmp_path, straight_steering_model, action):
    grid = empty_grid(block=True)
    device = rate_device()
    model = straight_steering_model(tmp_path, 3, 0 if action == "straight" else _full_bend(3), RATES)
    measured = plan_and_measure(make_planner("ga3c", model_path=str(model)),
                                PlanningProblem(grid, ENTRY, TARGET, device=device, seed=0))
    stats = _checked(measured, grid, device)
    assert stats["curvature"] == "ramped" and stats["reversed_rollouts"] == 0
    assert stats["curvature_rate_per_mm2"] == RATE


def test_a_rollout_whose_insertion_is_blocked_ends_on_a_path_its_ramped_steps_made(tmp_path, straight_steering_model):
    """The greedy rollout is inserted straight at the target through a vessel on the chord, so its
    insertion's connection is blocked: a policy that holds a full bend ramps its curvature round the
    vessel, and a later connection, ramping from the curvature it has to the arc onto the target,
    ends its path. The whole curve keeps the rate and re-integrates from its profile. (The
    chord-turn estimate differentiates the curvature vector in the world frame, which turns with the
    tangent: it reads sqrt(rate^2 + kappa^4), not the rate, where the curvature is kappa.)"""
    from test_ga3c_planner import vessel_grid_2d

    vessels = np.zeros((120, 80), bool)
    vessels[30:34, 38:43] = True
    grid = vessel_grid_2d(vessels, 1.25)
    device = rate_device().with_overrides(kappa_max_per_mm=0.04, max_curvature_rate_per_mm2=0.004)
    entry, target = (5, 40), (115, 40)
    problem = PlanningProblem(grid, entry, target, device=device, seed=0)
    bending = str(straight_steering_model(tmp_path, 2, _full_bend(2), RATES))
    measured = plan_and_measure(make_planner("ga3c", model_path=bending, mode="greedy"), problem)
    assert measured.result.success, measured.result.reason
    stats = measured.result.stats
    assert stats["rollouts"] == 1 and stats["path_from"] == "rollouts" and stats["chosen_policy_steps"] > 0
    points = measured.trajectory_ras
    assert np.linalg.norm(points[-1] - grid.index_to_ras_points(np.array(target, float))) < 1e-4
    kappa = measured.metrics.max_curvature_per_mm
    assert chord_turn_rates(points).max() <= np.hypot(0.004, kappa ** 2) * 1.005
    assert measured.metrics.feasible and measured.metrics.max_curvature_per_mm <= 0.04 * (1 + 1e-6)
    assert np.all(np.isfinite(stats["curvature_profile"]["v_ras"]))
    plan = steering_plan(points, device, insertion_ras=stats["insertion_direction_ras"],
                         curvature_profile=stats["curvature_profile"])
    back = integrate_profile(plan, step_mm=0.05)
    assert np.linalg.norm(back[-1] - points[-1]) < 0.05
    # A policy that holds straight has no way round: its one rollout dead-ends on the vessel.
    straight = str(straight_steering_model(tmp_path, 2, 0, RATES))
    alone = make_planner("ga3c", model_path=straight, mode="greedy").solve(problem)
    assert not alone.success and "dead end" in alone.reason


def test_a_ramped_model_refuses_devices_it_was_not_trained_for(tmp_path, straight_steering_model):
    grid = empty_grid()
    model = str(straight_steering_model(tmp_path, 3, 0, RATES))
    with pytest.raises(PlannerInputError, match="rates 0.0005 to 0.005 mm\\^-2; the device's is 0.01 mm\\^-2"):
        make_planner("ga3c", model_path=model).solve(PlanningProblem(grid, ENTRY, TARGET, device=rate_device(0.01)))
    with pytest.raises(PlannerInputError, match="steers a curvature that ramps"):
        make_planner("ga3c", model_path=model).solve(PlanningProblem(grid, ENTRY, TARGET, device=rate_device(None)))
    jumping = str(straight_steering_model(tmp_path, 3, 0))
    with pytest.raises(PlannerInputError, match="curvature may jump"):
        make_planner("ga3c", model_path=jumping).solve(PlanningProblem(grid, ENTRY, TARGET, device=rate_device()))


def test_the_cli_refuses_a_ramped_model_for_a_jumping_device_in_one_line(tmp_path, straight_steering_model, capsys):
    from CatheterRLPlannerLib.anatomy.grid_io import save_grid

    grid = empty_grid()
    save_grid(grid, tmp_path / "grid")
    model = str(straight_steering_model(tmp_path, 3, 0, RATES))
    point = lambda cell: ",".join(f"{v:.3f}" for v in grid.index_to_ras_points(np.array(cell, float)))
    code = main(["plan", "--grid", str(tmp_path / "grid"), "--planner", "ga3c", "--model", model, "--entry-anywhere",
                 "--entry", point(ENTRY), "--target", point(TARGET)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "steers a curvature that ramps" in err[0]


def test_without_the_connection_at_the_insertion_every_path_has_a_policy_step(tmp_path, straight_steering_model):
    """The ablation of what the policy itself steers to: on an open map the connection from the
    insertion is the plan (no policy step); without it, the path starts with the policy's steps."""
    grid = empty_grid()
    device = rate_device()
    model = str(straight_steering_model(tmp_path, 3, _full_bend(3), RATES))
    problem = PlanningProblem(grid, ENTRY, TARGET, device=device, seed=0)
    default = plan_and_measure(make_planner("ga3c", model_path=model), problem)
    assert _checked(default, grid, device)["chosen_policy_steps"] == 0
    ablated = plan_and_measure(make_planner("ga3c", model_path=model, connect_at_insertion=False,
                                            reaim_insertions=False), problem)
    assert _checked(ablated, grid, device)["chosen_policy_steps"] >= 1


def test_one_planner_plans_for_both_devices_with_each_ones_shipped_model():
    """Prepared for the grid (the model of curvature jumps), the same planner plans for a device
    whose curvature ramps with the shipped ramped model and its own environment, and back."""
    grid = empty_grid()
    planner = make_planner("ga3c")
    planner.prepare(grid)
    ramped = plan_and_measure(planner, PlanningProblem(grid, ENTRY, TARGET, device=rate_device(), seed=0))
    _checked(ramped, grid, rate_device())
    assert ramped.result.stats["model"].endswith("ga3c_steer_ramped_3d.safetensors")
    jumping = plan_and_measure(planner, PlanningProblem(grid, ENTRY, TARGET, seed=0))
    assert jumping.result.success and jumping.result.stats["model"].endswith("ga3c_steer_3d.safetensors")
