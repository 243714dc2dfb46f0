"""Device commands from a plan (entry, insertion direction, constant-curvature segments), and the
clearance profile along a path."""

from __future__ import annotations

import json

import numpy as np
import pytest

from CatheterRLPlannerLib.anatomy.grid import assemble_grid
from CatheterRLPlannerLib.anatomy.synthetic import synthetic_map
from CatheterRLPlannerLib.cli import main
from conftest import ras_text
from CatheterRLPlannerLib.device import Device
from CatheterRLPlannerLib.errors import PlannerInputError
from CatheterRLPlannerLib.planning import PlanningProblem, make_planner
from CatheterRLPlannerLib.planning.measure import plan_and_measure
from CatheterRLPlannerLib.steering import integrate_steering, steering_plan
from CatheterRLPlannerLib.trajectory import clearance_profile


def _deviation(points, back):
    """The largest distance from a planned sample to the re-integrated curve, and the end miss."""
    return (np.min(np.linalg.norm(points[:, None] - back[None], axis=2), axis=1).max(),
            np.linalg.norm(back[-1] - points[-1]))


def _circle(radius, turn, axis_up=True, step=0.5):
    """An arc in the R-S plane leaving the origin along +R and bending towards +S (or -S)."""
    s = np.arange(0, radius * turn + 1e-9, step)
    sign = 1.0 if axis_up else -1.0
    return np.stack([radius * np.sin(s / radius), np.zeros_like(s), sign * radius * (1 - np.cos(s / radius))], axis=1)


def test_one_arc_is_one_segment_with_its_curvature_and_plane():
    points = _circle(50.0, 0.8)
    plan = steering_plan(points)
    assert len(plan["segments"]) == 1
    segment = plan["segments"][0]
    assert segment["curvature_per_mm"] == pytest.approx(1 / 50.0, rel=1e-6)
    assert segment["length_mm"] == pytest.approx(np.linalg.norm(np.diff(points, axis=0), axis=1).sum(), rel=1e-3)
    np.testing.assert_allclose(plan["insertion_direction_ras"], [1, 0, 0], atol=1e-6)
    # Bending towards the patient's superior is the 0-degree reference; towards inferior is 180.
    assert segment["bending_plane_deg"] == pytest.approx(0.0, abs=1e-6)
    down = steering_plan(_circle(50.0, 0.8, axis_up=False))["segments"][0]
    assert abs(abs(down["bending_plane_deg"]) - 180.0) < 1e-6
    assert steering_plan(points, Device("d", 0.01, 2.0))["within_device_limit"] is False
    assert steering_plan(points, Device("d", 0.03, 2.0))["within_device_limit"] is True


@pytest.mark.parametrize("planner", ["lattice", "arcs", "astar", "rrtstar"])
def test_the_segments_reintegrate_onto_every_planners_curve(planner):
    grid = synthetic_map((60, 60, 60), 3, obstacle_fraction=0.12, catheter_radius_mm=0.5)
    device = Device("test", 0.05, 1.0)
    rng = np.random.default_rng(2)
    free = np.argwhere(grid.free)
    checked = 0
    for index in range(6):
        entry, target = (tuple(int(v) for v in free[rng.integers(len(free))]) for _ in range(2))
        measured = plan_and_measure(make_planner(planner), PlanningProblem(
            grid, entry, target, device=device, max_iterations=2000 if planner == "rrtstar" else None, seed=index))
        if not measured.reached:
            continue
        points = measured.trajectory_ras
        plan = steering_plan(points, device)
        json.dumps(plan)
        deviation, miss = _deviation(points, integrate_steering(plan, 0.02))
        assert deviation < 0.1 and miss < 0.1
        if planner in ("lattice", "arcs"):
            assert len(plan["segments"]) <= len(measured.result.stats["piece_kappa_per_mm"])
            assert plan["within_device_limit"]
        checked += 1
    assert checked >= 3


def test_a_degenerate_trajectory_is_refused():
    with pytest.raises(PlannerInputError, match="at least two"):
        steering_plan(np.zeros((1, 3)))
    with pytest.raises(PlannerInputError, match="non-zero length"):
        steering_plan(np.zeros((4, 3)))
    with pytest.raises(PlannerInputError, match="turns back"):
        steering_plan(np.array([[0, 0, 0], [1.0, 0, 0], [0.0, 0, 0.01], [1, 0, 0.02]]))


def test_the_clearance_profile_names_the_nearest_structure():
    shape = (40, 40, 40)
    vessels = np.zeros(shape, bool)
    vessels[20, 5:35, 30] = True                     # a vessel along j, above the path
    cst = np.zeros(shape, bool)
    cst[32, 20, 8] = True                            # a CST voxel below the path's far end
    outside = np.zeros(shape, bool)
    outside[:2] = True
    grid = assemble_grid({"outside_brain": outside, "vessels": vessels, "cst": cst}, None, np.eye(4), 0.5, {},
                         entry_min_height_mm=None)
    points = np.stack([np.linspace(4, 34, 31), np.full(31, 20.0), np.full(31, 20.0)], axis=1)
    profile = clearance_profile(grid, points)
    assert profile["nearest"][0] == "brain boundary"          # 2 mm from the outside, 10 from the vessel
    assert profile["nearest"][16] == "vessel"                 # i = 20: the vessel is 10 mm above
    assert profile["nearest"][-1] == "CST"                    # i = 34: the CST voxel is sqrt(4 + 144) away
    np.testing.assert_allclose(profile["depth_mm"], np.arange(31.0))
    np.testing.assert_allclose(profile["clearance_mm"][16], 10.0, atol=1e-6)


def test_plan_writes_the_steering_file_and_the_profile(open_grid_dir, tmp_path, capsys):
    folder, grid = open_grid_dir
    steering = tmp_path / "steer.json"
    code = main(["plan", "--entry-anywhere", "--grid", str(folder), "--entry", ras_text(grid, (5, 20, 20)), "--target",
                 ras_text(grid, (55, 20, 20)), "--out-steering", str(steering), "--json"])
    result = json.loads(capsys.readouterr().out)
    assert code == 0 and result["success"]
    plan = json.loads(steering.read_text(encoding="utf-8"))
    assert plan["format"] == "catheter-rl-planner-steering" and plan["device"]["name"] == "eden2020"
    deviation, miss = _deviation(np.asarray(result["trajectory_ras"]), integrate_steering(plan, 0.02))
    assert deviation < 0.1 and miss < 0.1
    profile = result["clearance_profile"]
    assert len(profile["depth_mm"]) == len(result["trajectory_ras"]) == len(profile["nearest"])
    assert min(profile["clearance_mm"]) == pytest.approx(result["min_clearance_mm"], abs=1e-3)
    assert profile["catheter_radius_mm"] == 1.25


def test_a_bad_steering_path_is_one_line_exit_2(open_grid_dir, tmp_path, capsys):
    folder, grid = open_grid_dir
    code = main(["plan", "--entry-anywhere", "--grid", str(folder), "--entry", ras_text(grid, (5, 20, 20)), "--target",
                 ras_text(grid, (55, 20, 20)), "--out-steering", str(tmp_path / "steer.txt")])
    captured = capsys.readouterr()
    assert code == 2 and "--out-steering must end with .json" in captured.err
    assert not (tmp_path / "steer.txt").exists()
