"""`catheter-rl-planner plan` end to end, with its error cases."""

import json

import numpy as np
import pytest

from CatheterRLPlannerLib.anatomy.grid import assemble_grid
from CatheterRLPlannerLib.anatomy.grid_io import save_grid
from CatheterRLPlannerLib.cli import main
from CatheterRLPlannerLib.markups import read_curve_points_ras

REQUIRED_KEYS = {"success", "reason", "time_s", "waypoints_ras", "length_mm", "max_curvature_per_mm",
                 "min_clearance_mm", "mean_clearance_mm", "smoothness_index", "feasible"}


@pytest.fixture
def grid_dir(tmp_path):
    shape = (40, 36, 30)
    vessels = np.zeros(shape, bool)
    vessels[18:22, 5:31, 10:20] = True                 # a slab between entry and target
    moat = np.zeros(shape, bool)
    moat[2:8, 2:8, 2:8] = True
    moat[3:7, 3:7, 3:7] = False                        # a sealed pocket at cells 3..6
    matrix = np.diag([1.0, 1.0, 1.0, 1.0])
    matrix[:3, 3] = (-20.0, -18.0, -15.0)
    grid = assemble_grid({"outside_brain": moat, "vessels": vessels, "cst": np.zeros(shape, bool)}, None, matrix,
                         0.5, {})
    save_grid(grid, tmp_path / "grid")
    return tmp_path / "grid", grid


def ras(grid, cell):
    return ",".join(f"{v:.3f}" for v in grid.index_to_ras_points(np.array(cell, float)))


@pytest.mark.parametrize("planner", ["astar", "rrtstar"])
def test_plan_json_and_markups(grid_dir, tmp_path, capsys, planner):
    folder, grid = grid_dir
    out = tmp_path / f"{planner}.mrk.json"
    code = main(["plan", "--entry-anywhere", "--grid", str(folder), "--planner", planner, "--entry", ras(grid, (10, 18, 15)),
                 "--target", ras(grid, (30, 18, 15)), "--iterations", "3000", "--seed", "3", "--out", str(out), "--json",
                 # A loose curvature limit: this test is about the JSON and the curve file, and a grid
                 # planner's detour round the slab bends more than the default catheter can.
                 "--kappa-max", "0.5"])
    stdout = capsys.readouterr().out
    assert code == 0
    result = json.loads(stdout)
    assert REQUIRED_KEYS <= set(result)
    assert result["success"] and result["reason"] == ""
    assert result["length_mm"] > 20.0, "the slab forces a detour longer than the 20 mm straight line"
    assert result["min_clearance_mm"] >= 0.5 - 1e-6
    np.testing.assert_allclose(result["waypoints_ras"][0], grid.index_to_ras_points(np.array([10, 18, 15.0])), atol=1e-3)
    curve = read_curve_points_ras(out)[0]
    np.testing.assert_allclose(curve[0], result["waypoints_ras"][0], atol=1e-3)
    np.testing.assert_allclose(curve[-1], result["waypoints_ras"][-1], atol=1e-3)


def test_negative_coordinates_are_accepted(grid_dir, capsys):
    folder, grid = grid_dir
    assert grid.index_to_ras_points(np.array([10, 18, 15.0]))[0] < 0
    code = main(["plan", "--entry-anywhere", "--grid", str(folder), "--entry", ras(grid, (10, 18, 15)), "--target", ras(grid, (12, 18, 15))])
    assert code == 0
    assert "lattice: a feasible path" in capsys.readouterr().out


@pytest.mark.parametrize("entry, target, message", [
    ((10, 18, 15), (300, 0, 0), "outside the grid"),
    ((20, 18, 15), (30, 18, 15), "lies in an obstacle (vessels"),
    ((10, 18, 15), (4, 4, 4), "unreachable"),
])
def test_plan_errors_exit_2(grid_dir, tmp_path, capsys, entry, target, message):
    folder, grid = grid_dir
    target_text = ras(grid, target) if max(target) < 100 else "300,0,0"
    out = tmp_path / "x.mrk.json"
    code = main(["plan", "--entry-anywhere", "--grid", str(folder), "--entry", ras(grid, entry), "--target", target_text, "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_plan_bad_arguments(grid_dir, tmp_path, capsys):
    folder, _ = grid_dir
    assert main(["plan", "--grid", str(folder), "--entry", "1,2", "--target", "1,2,3"]) == 2
    assert "3 comma-separated numbers" in capsys.readouterr().err
    assert main(["plan", "--grid", str(tmp_path), "--entry", "1,2,3", "--target", "1,2,3"]) == 2
    assert "not a grid folder" in capsys.readouterr().err
    assert main(["plan", "--grid", str(folder), "--planner", "dfs", "--entry", "1,2,3", "--target", "1,2,3"]) == 2
    assert "unknown planner" in capsys.readouterr().err
    assert main(["plan", "--grid", str(folder), "--entry", "1,2,3", "--target", "1,2,3", "--out", "x.json"]) == 2
    assert ".mrk.json" in capsys.readouterr().err


def test_plan_with_a_ga3c_model_file(grid_dir, tmp_path, capsys, straight_steering_model):
    folder, grid = grid_dir
    model = straight_steering_model(tmp_path, 3)
    arguments = ["plan", "--entry-anywhere", "--grid", str(folder), "--entry", ras(grid, (10, 18, 25)), "--target",
                 ras(grid, (30, 18, 25))]
    code = main(arguments + ["--planner", "ga3c", "--model", str(model), "--json"])
    result = json.loads(capsys.readouterr().out)
    assert code == 0 and result["success"], result["reason"]
    assert result["stats"]["action_space"] == "steer" and result["stats"]["model"] == str(model)
    assert result["length_mm"] == pytest.approx(20.0, abs=0.01)      # straight over the slab
    assert main(arguments + ["--planner", "astar", "--model", str(model)]) == 2
    assert "--model is for the ga3c planner" in capsys.readouterr().err
    # The rollouts: how many, and how many of them run from the target back to the entry.
    assert main(arguments + ["--planner", "ga3c", "--model", str(model), "--ga3c-k", "4", "--ga3c-reversed", "1",
                             "--json"]) == 0
    stats = json.loads(capsys.readouterr().out)["stats"]
    assert stats["rollouts"] == 4 and stats["reversed_rollouts"] == 4 and stats["chosen_reversed"]
    assert main(arguments + ["--planner", "ga3c", "--model", str(model), "--ga3c-reversed", "2"]) == 2
    error = capsys.readouterr().err
    assert "reversed rollouts must be in [0, 1]" in error and "Traceback" not in error
    assert main(arguments + ["--planner", "rrtstar", "--ga3c-k", "4"]) == 2
    assert "--ga3c-k is for the ga3c planner" in capsys.readouterr().err
    assert main(arguments + ["--planner", "arcs", "--ga3c-no-reaim"]) == 2
    assert "--ga3c-no-reaim is for the ga3c planner" in capsys.readouterr().err


def _pairs_file(tmp_path, grid, cell_pairs):
    path = tmp_path / "pairs.json"
    path.write_text(json.dumps([{"entry_ras": grid.index_to_ras_points(np.array(e, float)).tolist(),
                                 "target_ras": grid.index_to_ras_points(np.array(t, float)).tolist()}
                                for e, t in cell_pairs]), encoding="utf-8")
    return path


@pytest.mark.parametrize("planner", ["astar", "rrtstar"])
def test_plan_batch_prepares_once_and_matches_single_plans(grid_dir, tmp_path, capsys, planner):
    folder, grid = grid_dir
    cell_pairs = [((10, 18, 15), (30, 18, 15)), ((12, 10, 12), (28, 25, 18)), ((15, 30, 25), (25, 6, 5))]
    pairs = _pairs_file(tmp_path, grid, cell_pairs)
    code = main(["plan", "--entry-anywhere", "--grid", str(folder), "--planner", planner, "--pairs", str(pairs), "--iterations", "2000",
                 "--seed", "3", "--kappa-max", "0.5"])
    batch = json.loads(capsys.readouterr().out)
    assert code == 0 and batch["prepare_s"] >= 0 and [r["pair"] for r in batch["results"]] == [0, 1, 2]
    for index, (entry, target) in enumerate(cell_pairs):
        assert main(["plan", "--entry-anywhere", "--grid", str(folder), "--planner", planner, "--entry", ras(grid, entry), "--target",
                     ras(grid, target), "--iterations", "2000", "--seed", str(3 + index), "--json",
                     "--kappa-max", "0.5"]) == 0
        single = json.loads(capsys.readouterr().out)
        assert batch["results"][index]["waypoints_ras"] == single["waypoints_ras"]
        assert batch["results"][index]["length_mm"] == pytest.approx(single["length_mm"])


@pytest.mark.parametrize("content, message", [
    ("not json", "not valid JSON"),
    ("[]", "non-empty JSON list"),
    ('{"entry_ras": [0, 0, 0]}', "non-empty JSON list"),
    ('[{"entry_ras": [0, 0, 0]}]', "pair 0 needs target_ras"),
    ('[{"entry_ras": [0, 0], "target_ras": [0, 0, 0]}]', "pair 0 needs entry_ras"),
    ('[{"entry_ras": [0, 0, "x"], "target_ras": [0, 0, 0]}]', "pair 0 needs entry_ras"),
    ('[{"entry_ras": [0, 0, 0], "target_ras": [0, 0, 1e400]}]', "pair 0 needs target_ras"),
])
def test_a_bad_pairs_file_is_one_line_exit_2_and_prints_nothing(grid_dir, tmp_path, capsys, content, message):
    folder, _ = grid_dir
    pairs = tmp_path / "pairs.json"
    pairs.write_text(content, encoding="utf-8")
    code = main(["plan", "--grid", str(folder), "--pairs", str(pairs)])
    captured = capsys.readouterr()
    assert code == 2 and message in captured.err and len(captured.err.strip().splitlines()) == 1, captured.err
    assert captured.out == ""


def test_a_batch_takes_no_single_pair_options(grid_dir, tmp_path, capsys):
    folder, grid = grid_dir
    pairs = _pairs_file(tmp_path, grid, [((10, 18, 15), (30, 18, 15))])
    code = main(["plan", "--grid", str(folder), "--pairs", str(pairs), "--entry", ras(grid, (10, 18, 15))])
    assert code == 2 and "takes no --entry" in capsys.readouterr().err
    code = main(["plan", "--grid", str(folder)])
    assert code == 2 and "--pairs FILE" in capsys.readouterr().err


def test_a_batch_gives_a_bad_pair_its_own_status_and_plans_the_others(grid_dir, tmp_path, capsys):
    folder, grid = grid_dir
    pairs = tmp_path / "pairs.json"
    good = {"entry_ras": [float(v) for v in grid.index_to_ras_points(np.array([10, 18, 25]))],
            "target_ras": [float(v) for v in grid.index_to_ras_points(np.array([30, 18, 25]))]}
    pairs.write_text(json.dumps([{"entry_ras": [500, 0, 0], "target_ras": good["target_ras"]}, good,
                                 {"entry_ras": good["entry_ras"], "target_ras": [0.0, 0.0, 0.0]}]), encoding="utf-8")
    code = main(["plan", "--entry-anywhere", "--grid", str(folder), "--planner", "arcs", "--pairs", str(pairs),
                 "--kappa-max", "0.5"])
    captured = capsys.readouterr()
    results = json.loads(captured.out)["results"]
    assert code == 1 and captured.err == ""
    assert [r["status"] for r in results] == ["invalid_start", "exact_solution", "invalid_goal"]
    assert "outside the grid" in results[0]["reason"] and "obstacle" in results[2]["reason"]
    assert results[1]["success"] and results[1]["ends"]["entry_moved_mm"] == 0.0
    # --strict refuses the whole batch in one line, naming the first bad pair, and plans nothing.
    code = main(["plan", "--entry-anywhere", "--grid", str(folder), "--planner", "arcs", "--pairs", str(pairs),
                 "--kappa-max", "0.5", "--strict"])
    captured = capsys.readouterr()
    assert code == 2 and captured.out == "" and len(captured.err.strip().splitlines()) == 1
    assert "pair 0 is invalid" in captured.err and "outside the grid" in captured.err
    code = main(["plan", "--grid", str(folder), "--entry", good_text(good["entry_ras"]), "--strict"])
    assert code == 2 and "--strict applies to a batch" in capsys.readouterr().err


def good_text(point):
    return ",".join(f"{v:.3f}" for v in point)


def test_an_entry_outside_the_entry_region_is_refused_naming_the_nearest_entry(grid_dir, capsys):
    folder, grid = grid_dir
    entry, target = ras(grid, (10, 18, 25)), ras(grid, (30, 18, 25))
    code = main(["plan", "--grid", str(folder), "--planner", "arcs", "--entry", entry, "--target", target])
    err = capsys.readouterr().err
    assert code == 2 and "outside the entry region" in err and len(err.strip().splitlines()) == 1, err
    nearest = [float(v) for v in err.split("the nearest valid entry is ")[1].split(",")[:3]]
    cell = tuple(int(v) for v in np.round(grid.ras_to_index_points(np.array(nearest))))
    assert grid.masks["entry"][cell]
    # The named entry is taken (it may not reach the target: that is the planner's verdict, exit 0 or 1).
    code = main(["plan", "--grid", str(folder), "--planner", "arcs", "--entry", ",".join(map(str, nearest)),
                 "--target", target, "--kappa-max", "0.5", "--json"])
    assert code in (0, 1) and json.loads(capsys.readouterr().out)["ends"]["entry_moved_mm"] < 0.01


def test_moved_ends_are_reported_in_the_json_the_text_and_the_markups(grid_dir, tmp_path, capsys):
    folder, grid = grid_dir
    entry = grid.index_to_ras_points(np.array([10.3, 18.0, 25.4]))
    target = grid.index_to_ras_points(np.array([30.0, 18.0, 25.0]))
    out = tmp_path / "plan.mrk.json"
    code = main(["plan", "--entry-anywhere", "--grid", str(folder), "--planner", "arcs", "--kappa-max", "0.5",
                 "--entry", ",".join(f"{v:.4f}" for v in entry), "--target", ",".join(f"{v:.4f}" for v in target),
                 "--out", str(out)])
    text = capsys.readouterr().out
    assert code == 0 and "ends moved onto voxel centres: entry 0.50 mm" in text, text
    markup = json.loads(out.read_text(encoding="utf-8"))["markups"][0]
    moved = {m["name"]: m["value"] for m in markup["measurements"]}
    assert moved["entry moved"] == pytest.approx(0.5, abs=1e-3) and moved["target moved"] == pytest.approx(0, abs=1e-3)
    assert "entry 0.50 mm" in markup["controlPoints"][0]["description"]
