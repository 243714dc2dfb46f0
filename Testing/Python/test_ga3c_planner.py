"""The GA3C planner and the evaluation protocol, with a small model trained here on synthetic maps."""

import json

import numpy as np
import pytest

from CatheterRLPlannerLib.errors import InputReadError, PlannerInputError
from CatheterRLPlannerLib.evaluation.protocol import EvaluationConfig, json_summary, run_evaluation, write_outputs
from CatheterRLPlannerLib.planning import PlanningProblem, make_planner
from CatheterRLPlannerLib.rl.ga3c import MODEL_NAME
from CatheterRLPlannerLib.rl.maps import synthetic_map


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
    report = (tmp_path / "eval" / "report_2d.md").read_text()
    assert "Mann-Whitney" in report and "(paper)" in report and "Per test patient" in report
    for name in outputs["figures"].values():
        data = (tmp_path / "eval" / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    saved = json.loads((tmp_path / "eval" / "evaluation_2d.json").read_text())
    assert len(saved["records"]) == len(result["records"])


def test_evaluation_needs_a_model_per_fold():
    with pytest.raises(InputReadError, match="no GA3C model for fold 9"):
        run_evaluation(EvaluationConfig(dim=2, pairs=2, folds=(9,)), grids={9: synthetic_map((16, 16), seed=1)})


@pytest.mark.parametrize("dim", [2, 3])
def test_shipped_leave_one_out_models_never_saw_their_patient(dim):
    """Each fold's model is found by the protocol, and its card says it was trained without that patient."""
    from CatheterRLPlannerLib.evaluation.protocol import fold_model_path
    from CatheterRLPlannerLib.rl.ga3c import card_path_for

    for fold in range(1, 8):
        path = fold_model_path(dim, fold)
        assert path.exists(), f"missing {path}; train it with Resources/Models/configs/train_folds.py"
        card = json.loads(card_path_for(path).read_text())
        assert card["holdout_patient"] == fold
        trained = {entry["patient"] for entry in card["training_maps"]}
        assert trained == set(range(1, 8)) - {fold}
        assert card["holdout_evaluation"]["success_rate"] >= 0.8, card["holdout_evaluation"]
