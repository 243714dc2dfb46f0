"""GA3C steering plans are feasible by construction: arcs at the device's limit, exact curves, checked whole.

The mechanics are tested with a hand-set policy that always goes straight (conftest's
``straight_steering_model``): whatever a policy does, a returned plan is a chain of arcs within
the device's κ_max that keeps the clearance, measured so by the shared metrics.
"""

import json

import numpy as np
import pytest

from CatheterRLPlannerLib.cli import main
from CatheterRLPlannerLib.anatomy.synthetic import two_wall_maze
from CatheterRLPlannerLib.device import Device
from CatheterRLPlannerLib.errors import PlannerInputError
from CatheterRLPlannerLib.planning import PlanningProblem, make_planner
from CatheterRLPlannerLib.planning.measure import plan_and_measure
from CatheterRLPlannerLib.space.curves import PIECE_WIDTH, advance, reverse_pieces

from test_ga3c_planner import vessel_grid_2d

RADIUS_MM = 1.0


def _blocked_chord_grid():
    """80 x 60 cells of 1 mm; a 3 x 3 vessel on the middle of the chord from (5, 30) to (75, 30)."""
    vessels = np.zeros((80, 60), bool)
    vessels[39:42, 29:32] = True
    return vessel_grid_2d(vessels, RADIUS_MM), (5, 30), (75, 30)


def _device(kappa):
    return Device("test", kappa_max_per_mm=kappa, diameter_mm=2 * RADIUS_MM)


def test_reversed_pieces_trace_the_same_curve_backwards():
    rng = np.random.default_rng(0)
    start, heading = np.zeros(3), np.array([1.0, 0.0, 0.0])
    pieces = []
    for kappa, length in ((0.0, 5.0), (0.03, 12.0), (0.01, 8.0)):
        bend = rng.normal(size=3)
        bend -= bend @ heading * heading
        bend /= np.linalg.norm(bend)
        pieces.append(np.concatenate([start, heading, bend if kappa else np.zeros(3), [kappa, length]]))
        start, heading = (v[0] for v in advance(start[None], heading[None], pieces[-1][None, 6:9],
                                                 np.array([kappa]), np.array([length])))
    pieces = np.array(pieces)
    back = reverse_pieces(pieces)
    assert back.shape == (3, PIECE_WIDTH)
    np.testing.assert_allclose(back[0, :3], start, atol=1e-9)              # starts at the old end
    np.testing.assert_allclose(back[0, 3:6], -heading, atol=1e-9)          # heading the other way
    np.testing.assert_allclose(reverse_pieces(back), pieces, atol=1e-9)    # twice is the same curve
    ends, _ = advance(back[:, :3], back[:, 3:6], back[:, 6:9], back[:, 9], back[:, 10])
    np.testing.assert_allclose(ends[-1], pieces[0, :3], atol=1e-9)         # and ends at the old start
    np.testing.assert_allclose(ends[:-1], back[1:, :3], atol=1e-9)         # joined, piece to piece


@pytest.mark.parametrize("ndim", [2, 3])
def test_an_open_chord_is_one_straight_piece(tmp_path, ndim, straight_steering_model):
    from CatheterRLPlannerLib.anatomy.synthetic import synthetic_map

    model = straight_steering_model(tmp_path, ndim)
    grid = synthetic_map((40,) * ndim, seed=0, obstacle_fraction=0.0)
    start = (4,) + (20,) * (ndim - 1)
    goal = (33,) + (24,) + (20,) * (ndim - 2)
    device = Device("point", kappa_max_per_mm=0.014, diameter_mm=0.0)
    for mode, reversed_fraction in (("greedy", None), ("best_of_k", None), ("best_of_k", 1.0)):
        result = make_planner("ga3c", model_path=model, mode=mode, k=6, reversed_fraction=reversed_fraction).solve(
            PlanningProblem(grid, start, goal, seed=2, device=device))
        assert result.success, result.reason
        assert result.stats["piece_kappa_per_mm"] == [0.0]
        np.testing.assert_allclose(result.waypoints_ijk, np.asarray([start, goal], float), atol=1e-9)
        assert result.stats["rollouts"] == (1 if mode == "greedy" else 6)
        if reversed_fraction == 1.0:
            assert result.stats["reversed_rollouts"] == 6 and result.stats["chosen_reversed"]


def test_a_blocked_chord_is_passed_by_an_arc_within_the_limit(tmp_path, straight_steering_model):
    model = straight_steering_model(tmp_path, 2)
    grid, start, goal = _blocked_chord_grid()
    problem = PlanningProblem(grid, start, goal, seed=3, device=_device(0.03))
    measured = plan_and_measure(make_planner("ga3c", model_path=model, k=16), problem)
    result = measured.result
    assert result.success, result.reason
    # Never the straight line through the vessel: an arc from a rollout inserted at an angle.
    assert max(result.stats["piece_kappa_per_mm"]) > 0
    assert max(result.stats["piece_kappa_per_mm"]) <= 0.03 * (1 + 1e-9)
    assert measured.metrics.feasible and measured.metrics.min_clearance_mm >= RADIUS_MM
    assert measured.metrics.max_curvature_per_mm <= 0.03 * 1.01
    trajectory = grid.ras_to_index_points(result.trajectory_ras)
    np.testing.assert_allclose(trajectory[[0, -1]], np.asarray([start, goal], float), atol=1e-6)
    assert np.linalg.norm(np.diff(result.trajectory_ras, axis=0), axis=1).max() <= 0.5 + 1e-9


def test_the_device_limit_bounds_the_plans(tmp_path, straight_steering_model, capsys):
    """The same pair at kappa_max 0.01 and 0.03: each plan bends within its own limit, and they differ."""
    model = straight_steering_model(tmp_path, 2)
    grid, start, goal = _blocked_chord_grid()
    plans = {}
    for kappa in (0.01, 0.03):
        measured = plan_and_measure(make_planner("ga3c", model_path=model, k=16),
                                    PlanningProblem(grid, start, goal, seed=3, device=_device(kappa)))
        assert measured.result.success, (kappa, measured.result.reason)
        assert max(measured.result.stats["piece_kappa_per_mm"]) <= kappa * (1 + 1e-9)
        assert measured.metrics.feasible and measured.metrics.max_curvature_per_mm <= kappa * 1.01
        plans[kappa] = measured.result.trajectory_ras
    assert plans[0.01].shape != plans[0.03].shape or not np.allclose(plans[0.01], plans[0.03])
    # From the CLI: --kappa-max reaches the rollouts.
    from CatheterRLPlannerLib.anatomy.grid_io import save_grid
    from conftest import ras_text

    save_grid(grid, tmp_path / "grid")
    for kappa in (0.01, 0.03):
        code = main(["plan", "--entry-anywhere", "--grid", str(tmp_path / "grid"), "--planner", "ga3c", "--model", str(model),
                     "--ga3c-k", "16", "--entry", ras_text(grid, start), "--target", ras_text(grid, goal),
                     "--kappa-max", str(kappa), "--catheter-diameter", str(2 * RADIUS_MM), "--json"])
        payload = json.loads(capsys.readouterr().out)
        assert code == 0 and payload["success"], payload
        assert max(payload["stats"]["piece_kappa_per_mm"]) <= kappa * (1 + 1e-9)


def test_a_model_refuses_a_device_it_was_not_trained_for(tmp_path, straight_steering_model):
    model = straight_steering_model(tmp_path, 2)
    grid, start, goal = _blocked_chord_grid()
    with pytest.raises(PlannerInputError, match="trained for kappa_max 0.005 to 0.05"):
        make_planner("ga3c", model_path=model).solve(PlanningProblem(grid, start, goal, device=_device(0.1)))


def test_failure_says_why_and_the_lattice_fallback_completes_it(tmp_path, straight_steering_model):
    model = straight_steering_model(tmp_path, 2)
    vessels = np.zeros((80, 60), bool)
    vessels[9, 22:39] = True                    # a wall across the chord, just in front of the entry
    grid = vessel_grid_2d(vessels, RADIUS_MM)
    problem = PlanningProblem(grid, (5, 30), (75, 30), device=_device(0.05))
    failed = make_planner("ga3c", model_path=model, mode="greedy").solve(problem)
    assert not failed.success and failed.reason.startswith("collision: no admissible bend")
    rescued = plan_and_measure(make_planner("ga3c", model_path=model, mode="greedy", fallback="lattice"), problem)
    assert rescued.result.success, rescued.result.reason
    assert rescued.result.stats["fallback"] == "lattice" and rescued.result.stats["ga3c_failure"] == failed.reason
    assert rescued.metrics.feasible
    with pytest.raises(PlannerInputError, match="fallback is 'lattice'"):
        make_planner("ga3c", model_path=model, fallback="astar").solve(problem)


def test_a_trail_no_single_arc_completes_gets_a_two_arc_connection(tmp_path, straight_steering_model):
    """The straight policy runs into a wall across the chord; from a state of its trail, a first
    arc and a closing arc (each within the limit) pass the wall's end."""
    model = straight_steering_model(tmp_path, 2)
    vessels = np.zeros((80, 60), bool)
    vessels[40, 18:43] = True
    grid = vessel_grid_2d(vessels, RADIUS_MM)
    problem = PlanningProblem(grid, (5, 30), (75, 30), device=_device(0.05))
    measured = plan_and_measure(make_planner("ga3c", model_path=model, mode="greedy"), problem)
    assert measured.result.success, measured.result.reason
    stats = measured.result.stats
    assert stats["connection"] == "two arcs" and stats["fallback"] is None
    assert len(stats["piece_kappa_per_mm"]) >= 3 and max(stats["piece_kappa_per_mm"]) <= 0.05 * (1 + 1e-9)
    assert measured.metrics.feasible


@pytest.mark.parametrize("dim", [3, 2])
def test_no_success_of_the_shipped_models_is_infeasible_on_random_pairs_of_a_cohort_map(cohort_root, dim):
    """The shipped steering models on random free pairs of a cohort patient (2 mm, the default
    device, and a curvier one): each success is re-measured independently of the planner, from its
    points (Menger curvature, clearance interpolated every 0.5 mm), and is feasible."""
    from CatheterRLPlannerLib.anatomy import cohort
    from CatheterRLPlannerLib.device import default_device
    from CatheterRLPlannerLib.trajectory import trajectory_metrics

    grid3d = cohort.get_grid(2, "reduced", spacing_mm=2.0, root=cohort_root)
    grid = grid3d if dim == 3 else cohort.map2d_through_target(grid3d)
    rng = np.random.default_rng(2020 + dim)
    free = np.argwhere(grid.free)
    planner = make_planner("ga3c")
    successes = 0
    for kappa in (default_device().kappa_max_per_mm, 0.04):
        device = Device("test", kappa_max_per_mm=kappa, diameter_mm=2 * grid.catheter_radius_mm)
        for index in range(10):
            entry, target = (tuple(int(v) for v in free[rng.integers(len(free))]) for _ in range(2))
            measured = plan_and_measure(planner, PlanningProblem(grid, entry, target, device=device, seed=index))
            if not measured.result.success:
                assert measured.result.reason and not measured.reached     # a failure says why, returns no path
                continue
            successes += 1
            independent = trajectory_metrics(measured.trajectory_ras, grid, kappa)
            assert independent.feasible, (entry, target, kappa)
            assert independent.max_curvature_per_mm <= kappa * (1 + 1e-6) + 1e-7
            assert independent.min_clearance_mm >= grid.catheter_radius_mm - 1e-6
    assert successes >= 4          # the property is exercised, not vacuous


@pytest.mark.parametrize("dim", [2, 3])
def test_one_shipped_policy_serves_every_device_in_its_range(cohort_root, dim):
    """The shipped steering model of each dimension is one policy for 0.005-0.05 mm^-1 and 1-3 mm
    catheters (its card says so, and it sees the limit and the radius): on a cohort patient the same
    pair planned at 0.01 and at 0.03 mm^-1 gives feasible curves bounded by each limit, the 0.03 one
    bending beyond 0.01; thinner and thicker catheters in the range plan; a device outside it is
    refused with the model's range."""
    from CatheterRLPlannerLib.anatomy import cohort
    from CatheterRLPlannerLib.model.model_io import default_model_path, load_model

    network, card = load_model(default_model_path(dim, "steer"))
    assert tuple(card["config"]["env"]["kappa_range_per_mm"]) == (0.005, 0.05)
    assert card["config"]["env"]["observe_device"] and card["config"]["env"]["connect_goal"]
    assert (min(card["config"]["catheter_diameters_mm"]), max(card["config"]["catheter_diameters_mm"])) == (1.0, 3.0)
    grid3d = cohort.get_grid(2, "reduced", spacing_mm=2.0, root=cohort_root)
    grid = grid3d if dim == 3 else cohort.map2d_through_target(grid3d)
    planner = make_planner("ga3c")
    rng = np.random.default_rng(17 + dim)
    free = np.argwhere(grid.free)
    bent = None
    for index in range(40):
        entry, target = (tuple(int(v) for v in free[rng.integers(len(free))]) for _ in range(2))
        plans = {}
        for kappa in (0.01, 0.03):
            device = Device("test", kappa_max_per_mm=kappa, diameter_mm=2 * grid.catheter_radius_mm)
            plans[kappa] = plan_and_measure(planner, PlanningProblem(grid, entry, target, device=device, seed=index))
            if plans[kappa].result.success:
                assert plans[kappa].metrics.feasible
                assert max(plans[kappa].result.stats["piece_kappa_per_mm"]) <= kappa * (1 + 1e-9)
                assert plans[kappa].metrics.max_curvature_per_mm <= kappa * (1 + 1e-6) + 1e-7
        if all(plan.result.success for plan in plans.values()) and \
                max(plans[0.03].result.stats["piece_kappa_per_mm"]) > 0.01:
            bent = (entry, target)
            break
    assert bent is not None, "no pair planned at both limits with the 0.03 plan bending beyond 0.01"
    # A thinner catheter has more room: the pair plans again, and feasibly for its own radius.
    thin = grid.with_catheter_radius(0.5)
    measured = plan_and_measure(planner, PlanningProblem(thin, *bent, device=Device("thin", 0.03, 1.0), seed=1))
    assert measured.result.success and measured.metrics.feasible
    assert measured.metrics.min_clearance_mm >= 0.5 - 1e-6
    for kappa, diameter, message in ((0.06, 2 * grid.catheter_radius_mm, "trained for kappa_max 0.005 to 0.05"),
                                     (0.004, 2 * grid.catheter_radius_mm, "trained for kappa_max 0.005 to 0.05"),
                                     (0.014, 3.5, "trained for catheter diameters 1 to 3 mm")):
        wide = grid.with_catheter_radius(diameter / 2)
        cells = np.argwhere(wide.free)
        problem = PlanningProblem(wide, tuple(int(v) for v in cells[0]), tuple(int(v) for v in cells[-1]),
                                  device=Device("test", kappa_max_per_mm=kappa, diameter_mm=diameter))
        with pytest.raises(PlannerInputError, match=message):
            planner.solve(problem)


@pytest.mark.parametrize("dim,entry,target,seed", [(2, (53, 51), (81, 93), 336), (3, (97, 46, 76), (78, 67, 61), 47)])
def test_a_thin_set_of_clear_insertions_on_a_cohort_patient_is_found_by_re_aiming(cohort_root, dim, entry, target,
                                                                                 seed):
    """A pair of a cohort patient (2 mm, the default device) that only a thin set of insertion
    headings passes with one arc: the shipped model's 64 rollouts and their trails' connections miss
    it, and re-aiming the insertions by their arcs' clearance shortfall finds it. ``arcs``, which
    tries every single arc over a fine grid of headings, agrees that it is solvable. (Found among
    random pairs of the patient: in 2D the one of 400 where a re-aimed insertion was needed, in 3D
    the first of four in 114.)

    The thin set is the clearance map's: this is a test of the planner's search, so it reads the
    planners' answers on the map. (By exact distance to the CST's voxel centres the 3D arc comes
    about 0.3 mm inside the radius, and the measurement calls it infeasible: test_exact_margin.)"""
    from CatheterRLPlannerLib.anatomy import cohort
    from CatheterRLPlannerLib.device import default_device
    from CatheterRLPlannerLib.trajectory import curvature_within_limit, trajectory_metrics

    # The pair was found on the grid of vessels, CST and brain boundary alone, without margins.
    grid3d = cohort.get_grid(2, "reduced", spacing_mm=2.0, root=cohort_root, nogo_anatomy=False)
    grid = (grid3d if dim == 3 else cohort.map2d_through_target(grid3d)).with_catheter_radius(
        default_device().radius_mm)
    problem = PlanningProblem(grid, entry, target, seed=seed, objective="shortest")
    assert make_planner("arcs").solve(problem).success
    alone = make_planner("ga3c", reaim_insertions=False).solve(problem)
    assert not alone.success, "the rollouts alone now find it: the test no longer exercises re-aiming"
    result = make_planner("ga3c").solve(problem)
    assert result.success and result.stats["path_from"] == "re-aimed insertion"
    assert result.stats["chosen_pieces"] == 1 == result.record["chosen_pieces"]   # one arc
    independent = trajectory_metrics(result.trajectory_ras, grid, default_device().kappa_max_per_mm)
    assert independent.collision_free and independent.min_clearance_mm >= grid.catheter_radius_mm - 1e-6
    assert curvature_within_limit(independent.max_curvature_per_mm, default_device().kappa_max_per_mm)


def test_insertions_cover_the_devices_own_cone_beyond_the_training_cone(tmp_path, straight_steering_model,
                                                                        monkeypatch, capsys):
    """A wall across the chord that only an arc inserted steeper than the policy's 30-degree training
    cone clears: a 0.03 mm^-1 device may leave at up to asin(0.03 * 60 / 2) = 64 degrees, and a
    quarter of the rollouts are inserted there, so the plan finds it; without them it does not."""
    from CatheterRLPlannerLib.planning import ga3c_steering

    vessels = np.zeros((90, 110), bool)
    vessels[36:40, 39:71] = True
    grid = vessel_grid_2d(vessels, RADIUS_MM)
    problem = PlanningProblem(grid, (10, 55), (70, 55), device=_device(0.03), seed=0)
    model = str(straight_steering_model(tmp_path, 2))
    measured = plan_and_measure(make_planner("ga3c", model_path=model), problem)
    assert measured.result.success and measured.metrics.feasible
    assert measured.metrics.max_curvature_per_mm <= 0.03 * (1 + 1e-6)
    points = measured.trajectory_ras
    start_heading = (points[1] - points[0]) / np.linalg.norm(points[1] - points[0])
    chord = (points[-1] - points[0]) / np.linalg.norm(points[-1] - points[0])
    assert np.degrees(np.arccos(np.clip(start_heading @ chord, -1, 1))) > 30.0
    monkeypatch.setattr(ga3c_steering, "DEVICE_CONE_SHARE", {2: 0.0, 3: 0.0})
    alone = make_planner("ga3c", model_path=model, reaim_insertions=False).solve(problem)
    assert not alone.success and alone.stats["reaim_batches"] == 0
    # Searching the insertions again by their arcs' clearance shortfall reaches beyond the training
    # cone too, from the rollouts' own insertions: a policy that never bends cannot.
    reaimed = plan_and_measure(make_planner("ga3c", model_path=model), problem)
    assert reaimed.result.success and reaimed.metrics.feasible
    assert reaimed.result.stats["path_from"] == "re-aimed insertion" and reaimed.result.stats["reaim_batches"] >= 1
    assert reaimed.result.stats["insertion_shortfall_mm2"][0] > 0 == reaimed.result.stats["insertion_shortfall_mm2"][-1]
    points = reaimed.trajectory_ras
    start_heading = (points[1] - points[0]) / np.linalg.norm(points[1] - points[0])
    assert np.degrees(np.arccos(np.clip(start_heading @ chord, -1, 1))) > 30.0
    # From the CLI: --ga3c-no-reaim reaches the planner.
    from CatheterRLPlannerLib.anatomy.grid_io import save_grid
    from conftest import ras_text

    save_grid(grid, tmp_path / "grid")
    arguments = ["plan", "--entry-anywhere", "--grid", str(tmp_path / "grid"), "--planner", "ga3c", "--model", model, "--entry",
                 ras_text(grid, (10, 55)), "--target", ras_text(grid, (70, 55)), "--kappa-max", "0.03",
                 "--catheter-diameter", str(2 * RADIUS_MM), "--seed", "0", "--json"]
    assert main(arguments + ["--ga3c-no-reaim"]) == 1
    payload = json.loads(capsys.readouterr().out)
    assert not payload["success"] and payload["stats"]["reaim_batches"] == 0
    assert main(arguments) == 0
    payload = json.loads(capsys.readouterr().out)
    assert payload["success"] and payload["stats"]["path_from"] == "re-aimed insertion"


def test_the_trained_policy_beats_the_arcs_family_on_pairs_that_need_two_bends(tmp_path, straight_steering_model):
    """On 16 mazes that no single arc passes, the shipped 2D model's plans are feasible on at least
    80 % of the pairs, where the closed-form arcs family (single, two-arc and arc-straight-arc
    curves) passes at most a quarter (measured: 16 and 2 of 16).

    The control is a policy that never bends, given the same rollouts and connections. With the
    default 64 rollouts it also passes all 16: there, the insertion headings and the connections
    from the trails do the work. With 8 rollouts the policy's own steering decides, and the trained
    policy must pass at least 4 more mazes than the control (measured: trained 15, never bending 7;
    the model trained without hard starts passed 8)."""
    rng = np.random.default_rng(2020)
    device = _device(0.03)
    straight_model = straight_steering_model(tmp_path, 2)
    planners = {"trained": make_planner("ga3c"), "straight": make_planner("ga3c", model_path=straight_model),
                "trained_k8": make_planner("ga3c", k=8),
                "straight_k8": make_planner("ga3c", k=8, model_path=straight_model),
                "arcs": make_planner("arcs")}
    single = make_planner("arcs", two_arcs=False)
    wins = dict.fromkeys(planners, 0)
    pairs = 16
    for index in range(pairs):
        grid, entry, target = two_wall_maze(rng, RADIUS_MM)
        problem = PlanningProblem(grid, entry, target, device=device, seed=index)
        assert not plan_and_measure(single, problem).result.success          # no single arc: two bends needed
        for name, planner in planners.items():
            measured = plan_and_measure(planner, problem)
            if measured.result.success:
                assert measured.metrics.feasible
                assert measured.metrics.max_curvature_per_mm <= 0.03 * (1 + 1e-6)
                if name != "arcs":                   # no single arc passes: the path has policy steps
                    assert measured.result.stats["chosen_pieces"] >= 2, measured.result.stats
            wins[name] += measured.result.success
    assert wins["trained"] >= 0.8 * pairs, wins
    assert wins["arcs"] <= 0.25 * pairs, wins
    assert wins["trained_k8"] >= wins["straight_k8"] + 4, wins


def test_the_untrained_control_has_the_shipped_architecture_and_fresh_weights(tmp_path):
    """``Testing/Benchmarks/untrained_folds.py`` (the control the README's 'what the learned policy
    adds' compares with) writes, for every fold, a network that ``evaluate --model-dir`` finds under
    the shipped name, with the shipped model's shapes and card, and weights that are not its."""
    import subprocess
    import sys
    from pathlib import Path

    import torch

    from CatheterRLPlannerLib.anatomy.cohort import DEFAULT_PATIENT_IDS as COHORT_PATIENT_IDS
    from CatheterRLPlannerLib.model.model_io import fold_model_path, load_model

    script = Path(__file__).resolve().parents[1] / "Benchmarks" / "untrained_folds.py"
    done = subprocess.run([sys.executable, str(script), "--dim", "2", "--out", str(tmp_path)], capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    for fold in COHORT_PATIENT_IDS:
        shipped, shipped_card = load_model(fold_model_path(2, fold, action_space="steer"))
        fresh, card = load_model(fold_model_path(2, fold, tmp_path, "steer"))
        assert card["weights"] == f"untrained (seed {fold})" and card["config"] == shipped_card["config"]
        ours, theirs = fresh.state_dict(), shipped.state_dict()
        assert {k: v.shape for k, v in ours.items()} == {k: v.shape for k, v in theirs.items()}
        assert not any(torch.equal(ours[k], theirs[k]) for k in ours if ours[k].dtype.is_floating_point
                       and ours[k].numel() > 1 and theirs[k].abs().sum() > 0)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        name for fold in COHORT_PATIENT_IDS for name in (f"ga3c_steer_2d_fold{fold}.safetensors",
                                                         f"ga3c_steer_2d_fold{fold}_card.json"))
