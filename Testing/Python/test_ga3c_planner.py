"""The GA3C planner and the evaluation protocol, with a small model trained here on synthetic maps."""

import json

import numpy as np
import pytest

from CatheterRLPlannerLib.errors import InputReadError, PlannerInputError
from CatheterRLPlannerLib.evaluation.protocol import EvaluationConfig, json_summary, run_evaluation, write_outputs
from CatheterRLPlannerLib.planning import PlanningProblem, make_planner
from CatheterRLPlannerLib.model.model_io import MODEL_NAME
from CatheterRLPlannerLib.anatomy.synthetic import synthetic_map


def vessel_grid_2d(vessels: np.ndarray, radius_mm: float):
    """A 2D grid of 1 mm cells whose only obstacles are these vessel cells."""
    from CatheterRLPlannerLib.anatomy.grid import assemble_grid

    empty = np.zeros(vessels.shape, bool)
    matrix = np.zeros((4, 3))
    matrix[:2, :2] = np.eye(2)
    matrix[3, 2] = 1.0
    return assemble_grid({"outside_brain": empty, "vessels": vessels, "cst": empty}, None, matrix, radius_mm, {},
                         entry_min_height_mm=None)


@pytest.fixture(scope="session")
def small_model(trained_small_model):
    return trained_small_model["run"] / MODEL_NAME


def test_ga3c_planner_modes_reach_the_target(small_model):
    grid = synthetic_map((32, 32), seed=20_001)
    free = np.argwhere(grid.free)
    rng = np.random.default_rng(0)
    successes = {"greedy": 0, "best_of_k": 0}
    for _ in range(10):
        start, goal = (tuple(int(v) for v in free[i]) for i in rng.choice(len(free), 2, replace=False))
        for mode in successes:
            planner = make_planner("ga3c", model_path=small_model, mode=mode, k=8)
            result = planner.solve(PlanningProblem(grid, start, goal, seed=3))
            if result.success:
                successes[mode] += 1
                cells = result.waypoints_ijk.astype(int)
                assert tuple(cells[0]) == start and tuple(cells[-1]) == goal
                assert np.all(np.abs(np.diff(cells, axis=0)).max(axis=1) == 1)
                assert grid.free[tuple(cells.T)].all()
                assert result.stats["rollouts"] == (1 if mode == "greedy" else 8)
            else:
                assert result.reason.split(":")[0] in ("loop", "step limit", "collision")
    assert successes["best_of_k"] >= successes["greedy"] - 1
    assert successes["best_of_k"] >= 7


def test_a_plan_is_a_function_of_its_problem_and_seed(small_model):
    import torch

    grid = synthetic_map((32, 32), seed=20_002)
    free = np.argwhere(grid.free)
    problem = PlanningProblem(grid, tuple(free[0]), tuple(free[-1]), seed=5)
    planner = make_planner("ga3c", model_path=small_model, mode="best_of_k", k=8, dropout=0.3)
    outside = torch.get_rng_state()
    first = planner.solve(problem)
    assert torch.equal(torch.get_rng_state(), outside)           # the caller's stream is left alone
    torch.manual_seed(123)                                        # whatever the global stream holds
    second = planner.solve(problem)
    assert first.success == second.success and np.array_equal(first.waypoints_ijk, second.waypoints_ijk)
    assert first.stats["chosen_rollout"] == second.stats["chosen_rollout"] if first.success else True


def test_fallback_completes_failed_rollouts(small_model):
    # A wall with one gap far from the straight line: a short step limit makes GA3C fail.
    shape = (32, 32)
    grid = synthetic_map(shape, seed=1, obstacle_fraction=0.0)
    grid.occupancy[16, :] = True
    grid.occupancy[16, 2] = False
    start, goal = (4, 28), (28, 28)
    plain = make_planner("ga3c", model_path=small_model, mode="greedy", max_steps=12)
    failed = plain.solve(PlanningProblem(grid, start, goal))
    assert not failed.success and failed.reason
    rescued = make_planner("ga3c", model_path=small_model, mode="greedy", max_steps=12, fallback="astar").solve(
        PlanningProblem(grid, start, goal))
    assert rescued.success and rescued.stats["fallback"] in ("astar-completed", "astar-replaced")
    cells = rescued.waypoints_ijk.astype(int)
    assert tuple(cells[0]) == start and tuple(cells[-1]) == goal and grid.free[tuple(cells.T)].all()


def test_planner_errors(small_model, tmp_path):
    grid = synthetic_map((32, 32), seed=3)
    free = np.argwhere(grid.free)
    problem = PlanningProblem(grid, tuple(free[0]), tuple(free[-1]))
    with pytest.raises(InputReadError, match="does not exist"):
        make_planner("ga3c", model_path=tmp_path / "missing.safetensors").solve(problem)
    with pytest.raises(PlannerInputError, match="mode"):
        make_planner("ga3c", mode="beam")
    with pytest.raises(PlannerInputError, match="dropout"):
        make_planner("ga3c", dropout=1.0)
    with pytest.raises(PlannerInputError, match="temperature"):
        make_planner("ga3c", temperature=0.0)
    grid3d = synthetic_map((8, 8, 8), seed=3)
    free3 = np.argwhere(grid3d.free)
    with pytest.raises(PlannerInputError, match="2D model"):
        make_planner("ga3c", model_path=small_model).solve(PlanningProblem(grid3d, tuple(free3[0]), tuple(free3[-1])))


def test_evaluation_protocol_outputs(small_model, tmp_path):
    grids = {1: synthetic_map((32, 32), seed=30_001), 2: synthetic_map((32, 32), seed=30_002)}
    for grid in grids.values():
        grid.masks["entry"] = grid.free & (np.indices(grid.shape)[1] >= 28)
    config = EvaluationConfig(dim=2, pairs=6, folds=(1, 2), model_paths={1: str(small_model), 2: str(small_model)},
                              rrtstar_budget_s=0.2)
    result = run_evaluation(config, grids=grids)
    assert len(result["records"]) == 2 * 6 * 3
    pairs_by_planner = {}
    for record in result["records"]:
        pairs_by_planner.setdefault(record["planner"], []).append((record["fold"], tuple(record["entry_cell"]),
                                                                   tuple(record["target_cell"])))
    assert pairs_by_planner["ga3c"] == pairs_by_planner["astar"] == pairs_by_planner["rrtstar"]
    summary = json_summary(result)
    for name in ("ga3c", "astar", "rrtstar"):
        assert {"success_rate", "time_s_q25", "time_s_median", "time_s_q75", "smoothness_median",
                "feasible_rate"} <= set(summary[name])
    assert set(summary["ga3c"]["p_values"]) == {"astar", "rrtstar"}
    assert {"length_mm", "max_curvature_per_mm", "mean_clearance_mm", "min_clearance_mm"} <= set(
        summary["ga3c"]["p_values"]["astar"])
    outputs = write_outputs(result, config, tmp_path / "eval")
    report = (tmp_path / "eval" / "report_2d.md").read_text(encoding="utf-8")
    assert "Mann-Whitney" in report and "(paper)" in report and "Per test patient" in report
    for name in outputs["figures"].values():
        data = (tmp_path / "eval" / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    saved = json.loads((tmp_path / "eval" / "evaluation_2d.json").read_text(encoding="utf-8"))
    assert len(saved["records"]) == len(result["records"])


def test_evaluation_needs_a_model_per_fold():
    with pytest.raises(InputReadError, match="no GA3C model for fold 9"):
        run_evaluation(EvaluationConfig(dim=2, pairs=2, folds=(9,)), grids={9: synthetic_map((16, 16), seed=1)})


# Greedy success on 300 random pairs of the held-out patient that a shipped cell-move model must
# reach; a random policy reaches about 0.05.
SHIPPED_HOLDOUT_SUCCESS = 0.8
# A shipped steering model (one policy for 0.005-0.05 mm^-1, hard starts) against a random policy
# on the same held-out episodes: most random pairs at a randomly drawn limit cannot be made, and a
# random policy still succeeds where the goal connection does the work after a few steps, so the bar
# is relative (measured: 1.6 to 3.7 times on the 14 shipped steering models).
SHIPPED_STEER_OVER_RANDOM = 1.4


def _check_holdout_success(card: dict, network, cohort_root) -> None:
    """The card's held-out greedy success clears the bar of its action space."""
    from CatheterRLPlannerLib.training.config import TrainConfig
    from CatheterRLPlannerLib.training.ga3c import evaluate_policy
    from CatheterRLPlannerLib.training.maps import holdout_maps

    trained = card["holdout_evaluation"]["success_rate"]
    if network.env_config.action_space == "grid":
        assert trained >= SHIPPED_HOLDOUT_SUCCESS, card["holdout_evaluation"]
        return
    config = TrainConfig.from_dict(card["config"])
    assert config.holdout_patient == card["holdout_patient"]
    maps = holdout_maps(config, root=cohort_root)
    # The card's episodes: the same maps, count and seed (training.ga3c.export_model).
    random = evaluate_policy(network, maps, network.env_config, card["holdout_evaluation"]["episodes"],
                             seed=config.seed + 99, random_policy=True)["success_rate"]
    assert trained >= SHIPPED_STEER_OVER_RANDOM * random, (card["holdout_patient"], trained, random)


@pytest.mark.parametrize("dim,action_space", [(2, "grid"), (3, "grid"), (2, "steer"), (3, "steer")])
def test_shipped_leave_one_out_models_never_saw_their_patient(dim, action_space, cohort_root):
    """Each fold's model is found by the protocol, and its card says it was trained without that
    patient; on that patient's held-out episodes it beats its bar."""
    from CatheterRLPlannerLib.evaluation.protocol import fold_model_path
    from CatheterRLPlannerLib.model.model_io import load_model

    for fold in range(1, 8):
        path = fold_model_path(dim, fold, action_space=action_space)
        assert path.exists(), f"missing {path}; train it with Resources/Models/configs/train_folds.py"
        network, card = load_model(path)
        assert card["holdout_patient"] == fold
        assert card["config"]["env"].get("action_space", "grid") == action_space
        trained = {entry["patient"] for entry in card["training_maps"]}
        assert trained == set(range(1, 8)) - {fold}
        _check_holdout_success(card, network, cohort_root)


def test_landing_is_checked_between_its_points_not_only_at_them():
    from CatheterRLPlannerLib.space.validity import clearance_along
    from CatheterRLPlannerLib.space.validity import polyline_keeps_clearance

    wall = np.zeros((60, 60), bool)
    wall[30, 33] = True                           # one obstacle cell beside the segment's middle
    grid = vessel_grid_2d(wall, 2.0)
    segment = np.array([[20.0, 31.3], [40.0, 31.3]])
    assert grid.free[20:41, 31].all()                          # the cells it passes through are free
    # Both ends are far from the obstacle; its middle passes 1.7 mm from it, inside the 2 mm radius.
    assert (clearance_along(grid, grid.index_to_ras_points(segment)) >= grid.catheter_radius_mm).all()
    assert not polyline_keeps_clearance(grid, segment)
    assert polyline_keeps_clearance(grid, segment + [0.0, -6.0])


def test_ranking_never_chooses_a_trajectory_that_loses_clearance():
    from CatheterRLPlannerLib.planning.ga3c_planner import GA3CPlanner

    wall = np.zeros((60, 60), bool)
    wall[30, 33] = True
    grid = vessel_grid_2d(wall, 2.0)
    straight_but_too_close = np.stack([np.arange(20.0, 41.0), np.full(21, 31.3)], axis=1)
    detour = np.vstack([[20.0, 31.3], [25.0, 26.0], [35.0, 26.0], [40.0, 31.3]])
    planner = GA3CPlanner()
    # The straight path is smoother and shorter, but only the detour keeps the catheter clear.
    assert planner.rank(grid, [straight_but_too_close, detour], 0.014) == 1
    assert planner.rank(grid, [straight_but_too_close], 0.014) is None


@pytest.mark.parametrize("dim,action_space", [(2, "grid"), (3, "grid"), (2, "steer"), (3, "steer")])
def test_shipped_default_models_hold_out_patient_7(dim, action_space, cohort_root):
    from CatheterRLPlannerLib.model.model_io import default_model_path
    from CatheterRLPlannerLib.model.model_io import load_model

    path = default_model_path(dim, action_space)
    network, card = load_model(path)
    assert network.env_config.ndim == dim and network.env_config.action_space == action_space
    assert card["holdout_patient"] == 7
    assert {entry["patient"] for entry in card["training_maps"]} == {1, 2, 3, 4, 5, 6}
    _check_holdout_success(card, network, cohort_root)


def _rollout_actions(model_path, grid, start, goal, batch, steps, drop=None):
    """Actions (steps, batch) of the planner's rollout policy from one start, all rollouts running
    except rollout ``drop[0]`` from step ``drop[1]`` on."""
    import torch

    from CatheterRLPlannerLib.planning.ga3c_planner import RolloutPolicy
    from CatheterRLPlannerLib.rl import EnvConfig, make_env
    from CatheterRLPlannerLib.model.model_io import load_model

    network, _ = load_model(model_path)
    config = EnvConfig(**{**network.env_config.__dict__, "start_region": "free", "target_region": "free"})
    env = make_env([grid], batch, config, seed=0, auto_reset=False, regions=False)
    for rollout in range(batch):
        env.set_state(rollout, 0, start, goal)
    policy = RolloutPolicy(network, batch, temperature=1.0, dropout=0.2 if batch > 1 else 0.0, seed=11)
    history = []
    with torch.inference_mode():
        for step in range(steps):
            running = np.arange(batch)
            if drop is not None and step >= drop[1]:
                running = running[running != drop[0]]
            actions = policy.act(env, running)
            env.step(actions)
            history.append(actions)
    return np.array(history)


@pytest.mark.parametrize("ndim", [2, 3])
def test_rollout_zero_of_best_of_k_is_the_greedy_plan(ndim):
    from CatheterRLPlannerLib.model.model_io import default_model_path

    grid = synthetic_map((40, 40) if ndim == 2 else (24, 24, 24), seed=5, obstacle_fraction=0.05)
    free = np.argwhere(grid.free)
    start, goal = free[len(free) // 10], free[-len(free) // 10]
    model = default_model_path(ndim, "steer")
    greedy = _rollout_actions(model, grid, start, goal, batch=1, steps=12)
    batch = _rollout_actions(model, grid, start, goal, batch=6, steps=12)
    assert np.array_equal(batch[:, 0], greedy[:, 0])
    assert not np.array_equal(batch[:, 1:], np.repeat(batch[:, :1], 5, axis=1))   # the others sample


def test_a_rollouts_choices_do_not_depend_on_which_others_still_run():
    from CatheterRLPlannerLib.model.model_io import default_model_path

    grid = synthetic_map((40, 40), seed=6, obstacle_fraction=0.05)
    free = np.argwhere(grid.free)
    start, goal = free[len(free) // 10], free[-len(free) // 10]
    model = default_model_path(2, "steer")
    everyone = _rollout_actions(model, grid, start, goal, batch=5, steps=15)
    one_ended = _rollout_actions(model, grid, start, goal, batch=5, steps=15, drop=(2, 4))
    assert np.array_equal(np.delete(everyone, 2, axis=1), np.delete(one_ended, 2, axis=1))
    assert np.all(one_ended[4:, 2] == 0)


def test_the_split_forward_pass_matches_the_fused_sequence_pass():
    import torch

    from CatheterRLPlannerLib.model.model_io import default_model_path
    from CatheterRLPlannerLib.model.model_io import load_model

    network, _ = load_model(default_model_path(3, "steer"))
    generator = torch.Generator().manual_seed(0)
    batch = 5
    patch = torch.rand((batch,) + network.patch_shape, generator=generator)
    vector = torch.rand(batch, network.env_config.vector_size, generator=generator)
    mask = torch.rand(batch, network.env_config.action_count, generator=generator) > 0.3
    state = network.initial_state(batch)
    with torch.inference_mode():
        logits, value, (h, c) = network(patch, vector, mask, state)
        sequence_logits, sequence_value = network.forward_sequence(patch[None], vector[None], mask[None], state,
                                                                   torch.zeros(0, batch, dtype=torch.bool))
    assert torch.allclose(logits, sequence_logits[0], atol=1e-5) and torch.allclose(value, sequence_value[0], atol=1e-5)


def test_batched_clearance_checks_match_single_ones():
    from CatheterRLPlannerLib.space.validity import polyline_keeps_clearance, polylines_keep_clearance

    vessels = np.zeros((60, 60), bool)
    vessels[30, 20:40] = True
    grid = vessel_grid_2d(vessels, radius_mm=1.5)
    polylines = [np.array([[10.0, 10.0], [50.0, 10.0]]), np.array([[10.0, 30.0], [50.0, 30.0]]),
                 np.array([[25.0, 45.0], [35.0, 50.0], [45.0, 45.0]])]
    assert list(polylines_keep_clearance(grid, polylines)) == [polyline_keeps_clearance(grid, p) for p in polylines] == [True, False, True]


def test_plans_on_a_1mm_grid_agree_with_the_2mm_grid(cohort_root):
    """The 2 mm models plan the default 1 mm grids on their 2 mm view: the same pairs succeed alike
    (within 2 of 8), and every 1 mm plan is feasible on the 1 mm grid itself. On grids of vessels,
    CST and boundary, as the test was made: with the no-go anatomy's margins the two resolutions
    disagree for every planner (arcs on 2 of these 8 pairs), and GA3C's 2 mm view loses one more."""
    from CatheterRLPlannerLib.anatomy import cohort
    from CatheterRLPlannerLib.evaluation.protocol import draw_pairs
    from CatheterRLPlannerLib.planning.measure import measure_result

    coarse = cohort.get_grid(2, "reduced", spacing_mm=2.0, root=cohort_root, nogo_anatomy=False)
    fine = cohort.get_grid(2, "reduced", spacing_mm=1.0, root=cohort_root, nogo_anatomy=False)
    pairs = []
    for entry, target in draw_pairs(coarse, 30, seed=5):
        cells = [tuple(int(v) for v in np.rint(fine.ras_to_index_points(coarse.index_to_ras_points(
            np.asarray([c], float)))[0])) for c in (entry, target)]
        if not any(fine.occupancy[c] for c in cells):
            pairs.append(((entry, target), tuple(cells)))
    pairs = pairs[:8]
    assert len(pairs) == 8
    planner = make_planner("ga3c")
    coarse_success = fine_success = 0
    for index, (coarse_pair, fine_pair) in enumerate(pairs):
        coarse_success += planner.solve(PlanningProblem(coarse, *coarse_pair, seed=index, objective="shortest")).success
        result = planner.solve(PlanningProblem(fine, *fine_pair, seed=index, objective="shortest"))
        assert result.stats["planning_view"]["factor"] == 2
        if result.success:
            fine_success += 1
            # The exact curve, measured on the 1 mm grid itself, is feasible and ends on the pair.
            measured = measure_result(result, PlanningProblem(fine, *fine_pair))
            assert measured.result.success, measured.result.reason
            np.testing.assert_allclose(fine.ras_to_index_points(result.trajectory_ras)[[0, -1]],
                                       np.asarray(fine_pair, float), atol=1e-6)
    assert abs(coarse_success - fine_success) <= 2, (coarse_success, fine_success)
    assert fine_success >= 5
