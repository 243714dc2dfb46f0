"""Never plan on wrong data: bad input files, tampered grid folders, interrupted and concurrent writes.

Each case is reproduced for real and must end in one clear line (exit code 2 on the CLI, a typed
exception in the API) or in the right result, and leave nothing behind.
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk

from CatheterRLPlannerLib.anatomy.build import GridConfig, build_grid
from CatheterRLPlannerLib.anatomy.grid_io import load_grid, save_grid
from CatheterRLPlannerLib.anatomy.readers import check_image_complete, read_image
from CatheterRLPlannerLib.cli import main
from CatheterRLPlannerLib.errors import InputReadError, PlannerInputError

CLI = [sys.executable, "-m", "CatheterRLPlannerLib.cli"]


def _truncate(source: Path, target: Path, fraction: float) -> Path:
    data = source.read_bytes()
    target.write_bytes(data[:int(len(data) * fraction)])
    return target


def _grid_digest(grid_dir: Path) -> str:
    """Everything a loaded grid holds: volumes, masks, geometry, radius and metadata."""
    grid = load_grid(grid_dir)
    digest = hashlib.sha256(grid.occupancy.tobytes() + grid.clearance_mm.tobytes())
    for name in sorted(grid.masks):
        digest.update(name.encode() + grid.masks[name].tobytes())
    digest.update(np.asarray(grid.index_to_ras, float).tobytes() + str(grid.catheter_radius_mm).encode())
    digest.update(json.dumps(grid.metadata, sort_keys=True, default=str).encode())
    return digest.hexdigest()


# --------------------------------------------------------------------------------------------
# Bad input files
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name, compress", [("tof.nii.gz", True), ("tof.nii", False), ("tof.nrrd", True),
                                            ("tof.nrrd", False), ("tof.mha", True), ("tof.mha", False)])
@pytest.mark.parametrize("fraction", [0.6, 0.95])
def test_truncated_images_are_refused(phantom, tmp_path, name, compress, fraction):
    image = sitk.ReadImage(str(phantom["tof"]))
    whole = tmp_path / f"whole_{name}"
    sitk.WriteImage(image, str(whole), compress)
    check_image_complete(whole)                     # the whole file passes
    cut = _truncate(whole, tmp_path / name, fraction)
    with pytest.raises(InputReadError, match="cannot read ToF .*(truncated|ends early)"):
        read_image(cut, "ToF")


def test_truncated_tof_on_the_cli_is_one_line_exit_2_and_writes_nothing(phantom, tmp_path, capsys):
    whole = tmp_path / "tof.nii.gz"
    sitk.WriteImage(sitk.ReadImage(str(phantom["tof"])), str(whole), True)
    cut = _truncate(whole, tmp_path / "cut.nii.gz", 0.6)
    out = tmp_path / "g"
    code = main(["grid", "--t1", str(phantom["t1"]), "--tof", str(cut), "--spacing", "4", "--extent", "120",
                 "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and "truncated" in err
    assert not out.exists()


def test_a_fifo_is_refused_not_waited_on(tmp_path):
    fifo = tmp_path / "t1.nii.gz"
    os.mkfifo(fifo)
    with pytest.raises(InputReadError, match="not a regular file"):
        read_image(fifo, "T1")


# --------------------------------------------------------------------------------------------
# Tampered grid folders
# --------------------------------------------------------------------------------------------
@pytest.fixture
def two_grids(phantom, tmp_path):
    folders = {}
    for spacing in (4.0, 6.0):
        grid = build_grid(phantom["t1"], phantom["tof"], phantom["cst"], None,
                          GridConfig(spacing_mm=spacing, extent_mm=120.0))
        folders[spacing] = tmp_path / f"grid_{spacing:g}"
        save_grid(grid, folders[spacing])
    return folders


def test_a_saved_grid_carries_a_manifest_and_loads(two_grids):
    folder = two_grids[4.0]
    manifest = json.loads((folder / "grid.json").read_text(encoding="utf-8"))["manifest"]
    assert set(manifest) == {"occupancy.nrrd", "clearance_mm.nrrd", "labels.nrrd", "nogo_clearance_mm.nrrd"}
    for name, entry in manifest.items():
        assert entry["sha256"] == hashlib.sha256((folder / name).read_bytes()).hexdigest()
    assert load_grid(folder).shape == (30, 30, 30)


@pytest.mark.parametrize("name", ["occupancy.nrrd", "clearance_mm.nrrd", "labels.nrrd"])
def test_a_file_of_another_grid_is_refused(two_grids, name):
    """The disk-full case: the new occupancy beside the old three files, or any other mix."""
    target, other = two_grids[4.0], two_grids[6.0]
    (target / name).write_bytes((other / name).read_bytes())
    with pytest.raises(InputReadError, match="not the file its grid.json describes"):
        load_grid(target)


def test_a_clearance_of_another_shape_is_refused_even_without_a_manifest(two_grids):
    """The shape check does not lean on the manifest: a legacy folder cannot crash a planner either."""
    target, other = two_grids[4.0], two_grids[6.0]
    summary = json.loads((target / "grid.json").read_text(encoding="utf-8"))
    del summary["manifest"], summary["checksum"]          # a folder of the first format
    (target / "grid.json").write_text(json.dumps(summary), encoding="utf-8")
    (target / "clearance_mm.nrrd").write_bytes((other / "clearance_mm.nrrd").read_bytes())
    with pytest.raises(InputReadError, match="clearance_mm.nrrd has shape"):
        load_grid(target)


@pytest.mark.parametrize("change, message", [
    (lambda s: s.pop("ijk_to_ras"), "lacks ijk_to_ras"),
    (lambda s: s.pop("catheter_radius_mm"), "lacks catheter_radius_mm"),
    (lambda s: s.__setitem__("ijk_to_ras", [[0, 0, 0, 1]] * 4), "singular"),
    (lambda s: s.__setitem__("ijk_to_ras", [[float("nan")] * 4] * 4), "not a finite"),
    (lambda s: s.__setitem__("catheter_radius_mm", -1), "catheter radius"),
    (lambda s: s.__setitem__("shape", [3, 3]), "shape"),
    (lambda s: s.__setitem__("ndim", 5), "ndim"),
])
def test_a_damaged_grid_json_is_one_clear_line(two_grids, capsys, change, message):
    folder = two_grids[4.0]
    summary = json.loads((folder / "grid.json").read_text(encoding="utf-8"))
    change(summary)
    (folder / "grid.json").write_text(json.dumps(summary), encoding="utf-8")
    with pytest.raises(InputReadError, match=message):
        load_grid(folder)
    code = main(["plan", "--grid", str(folder), "--entry", "0,0,30", "--target", "0,0,0", "--planner", "astar"])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1


def test_an_edited_grid_json_is_refused(two_grids):
    folder = two_grids[4.0]
    summary = json.loads((folder / "grid.json").read_text(encoding="utf-8"))
    summary["catheter_radius_mm"] = 0.25            # valid, but not what was saved
    (folder / "grid.json").write_text(json.dumps(summary), encoding="utf-8")
    with pytest.raises(InputReadError, match="changed after it was saved"):
        load_grid(folder)


def test_grid_json_that_is_not_an_object_or_not_json(two_grids):
    folder = two_grids[4.0]
    (folder / "grid.json").write_text("[1, 2]", encoding="utf-8")
    with pytest.raises(InputReadError, match="not a grid description"):
        load_grid(folder)
    (folder / "grid.json").write_bytes(b"\xff\xfe{")
    with pytest.raises(InputReadError, match="cannot read"):
        load_grid(folder)


def test_a_fifo_in_a_grid_folder_is_refused(two_grids):
    folder = two_grids[4.0]
    (folder / "labels.nrrd").unlink()
    os.mkfifo(folder / "labels.nrrd")
    with pytest.raises(InputReadError, match="not a regular file"):
        load_grid(folder)


def test_a_missing_file_says_the_folder_is_incomplete(two_grids):
    folder = two_grids[4.0]
    (folder / "occupancy.nrrd").unlink()
    with pytest.raises(InputReadError, match="incomplete"):
        load_grid(folder)


# --------------------------------------------------------------------------------------------
# Interrupted and concurrent writes (real processes)
# --------------------------------------------------------------------------------------------
def _grid_command(phantom, out: Path, spacing: float) -> list[str]:
    return CLI + ["grid", "--t1", str(phantom["t1"]), "--tof", str(phantom["tof"]), "--cst", str(phantom["cst"]),
                  "--spacing", str(spacing), "--extent", "120", "--out", str(out)]


def test_a_grid_process_killed_mid_save_leaves_the_old_grid_or_the_new_one(phantom, two_grids, tmp_path):
    """SIGKILL a real `grid` writing over a good grid at many moments: every load afterwards gives the
    old grid or the new one whole, never a mix, and no partial folder stays visible as the grid."""
    old_digest = _grid_digest(two_grids[6.0])
    new_digest = _grid_digest(two_grids[4.0])
    out = tmp_path / "target"
    started = time.perf_counter()
    subprocess.run(_grid_command(phantom, tmp_path / "timing", 4.0), check=True, capture_output=True)
    duration = time.perf_counter() - started
    outcomes = []
    # Kill moments spread over the run's last part, where the folder is written and swapped.
    for fraction in np.linspace(0.6, 1.1, 12):
        save_grid(load_grid(two_grids[6.0]), out)
        process = subprocess.Popen(_grid_command(phantom, out, 4.0), stdout=subprocess.DEVNULL,
                                   stderr=subprocess.DEVNULL)
        time.sleep(float(fraction) * duration)
        process.send_signal(signal.SIGKILL)
        process.wait()
        digest = _grid_digest(out)
        assert digest in (old_digest, new_digest), "a killed save must never leave a mix"
        outcomes.append("old" if digest == old_digest else "new")
    # The next save removes what killed writers left behind.
    save_grid(load_grid(two_grids[4.0]), out)
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".target")]
    assert "old" in outcomes, outcomes


def test_two_grid_processes_on_one_folder_give_one_grid_or_the_other(phantom, two_grids, tmp_path):
    expected = {_grid_digest(two_grids[4.0]): "4 mm", _grid_digest(two_grids[6.0]): "6 mm"}
    out = tmp_path / "shared"
    seen = []
    for trial in range(6):
        processes = [subprocess.Popen(_grid_command(phantom, out, spacing), stdout=subprocess.DEVNULL,
                                      stderr=subprocess.PIPE) for spacing in (4.0, 6.0)]
        for process in processes:
            _, err = process.communicate(timeout=300)
            assert process.returncode == 0, err.decode()
        seen.append(expected[_grid_digest(out)])
        leftovers = [p.name for p in tmp_path.iterdir() if p.name.startswith(".shared")]
        assert not leftovers, leftovers
    assert set(seen) <= {"4 mm", "6 mm"}


# --------------------------------------------------------------------------------------------
# Bad arguments on the command line: one line, exit code 2, nothing written
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("extra, message", [
    (["--extent", "inf"], "finite"),
    (["--extent", "4000", "--spacing", "1"], "GiB of memory"),
    (["--cst-radius", "1e9"], "CST tube radius"),
    (["--cst-radius", "nan"], "CST tube radius"),
    (["--target", "0,0,0,1e9"], "target radius"),
    (["--catheter-diameter", "400"], "leaves no free space"),
    (["--spacing", "nan"], "spacing"),
])
def test_grid_arguments_out_of_range(phantom, tmp_path, capsys, extra, message):
    out = tmp_path / "g"
    code = main(["grid", "--t1", str(phantom["t1"]), "--tof", str(phantom["tof"]), "--extent", "120", "--spacing", "4",
                 "--out", str(out)] + extra)
    err = capsys.readouterr().err
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()


def test_a_grid_output_folder_of_something_else_is_not_replaced(phantom, tmp_path, capsys):
    precious = tmp_path / "mine"
    precious.mkdir()
    (precious / "notes.txt").write_text("keep me", encoding="utf-8")
    code = main(["grid", "--t1", str(phantom["t1"]), "--tof", str(phantom["tof"]), "--extent", "120", "--spacing", "4",
                 "--out", str(precious)])
    assert code == 2 and "not a grid's" in capsys.readouterr().err
    assert (precious / "notes.txt").read_text(encoding="utf-8") == "keep me"


def test_a_target_only_in_obstacles_is_warned_about(phantom, tmp_path, capsys):
    # The vessel runs along S at R = 15, A = 0: a 1 mm target on its axis lies inside it.
    code = main(["grid", "--t1", str(phantom["t1"]), "--tof", str(phantom["tof"]), "--extent", "120", "--spacing", "4",
                 "--target", "15,0,0,1", "--out", str(tmp_path / "g")])
    assert code == 0 and "warning: the target region lies entirely inside obstacles" in capsys.readouterr().err


@pytest.fixture
def small_grid_dir(two_grids):
    return two_grids[4.0]


def _free_points(grid_dir):
    grid = load_grid(grid_dir)
    cells = np.argwhere(grid.masks["entry"])[:1].tolist() + np.argwhere(grid.free)[len(np.argwhere(grid.free)) // 2:][:1].tolist()
    points = grid.index_to_ras_points(np.asarray(cells, float))
    return [",".join(f"{v:.3f}" for v in p) for p in points]


@pytest.mark.parametrize("extra, message", [
    (["--planner", "rrtstar", "--seed", str(2 ** 63)], "seed"),
    (["--planner", "astar", "--seed", "-1"], "seed"),
    (["--planner", "astar", "--step-mm", "1e-9"], "trajectory step"),
    (["--planner", "astar", "--clearance-weight", "nan"], "clearance weight"),
    (["--planner", "astar", "--clearance-weight", "-1"], "clearance weight"),
    (["--planner", "rrtstar", "--budget-s", "nan"], "time budget"),
])
def test_plan_arguments_out_of_range(small_grid_dir, tmp_path, capsys, extra, message):
    entry, target = _free_points(small_grid_dir)
    out = tmp_path / "path.mrk.json"
    code = main(["plan", "--entry-anywhere", "--grid", str(small_grid_dir), "--entry", entry, "--target", target,
                 "--out", str(out)] + extra)
    err = capsys.readouterr().err
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()


def test_an_entry_on_the_target_is_one_clear_answer_for_every_planner(small_grid_dir):
    """Entry and target in one cell: every planner refuses the problem alike (it used to be a proof of
    infeasibility for one, no path for another and a 0 mm success for two)."""
    from CatheterRLPlannerLib.planning import InvalidProblemError, PlanningProblem, make_planner

    grid = load_grid(small_grid_dir)
    cell = tuple(int(v) for v in np.argwhere(grid.free)[0])
    for name in ("astar", "rrtstar", "arcs", "lattice"):
        with pytest.raises(InvalidProblemError, match="same cell"):
            make_planner(name).solve(PlanningProblem(grid, cell, cell, max_iterations=200))


# --------------------------------------------------------------------------------------------
# Hostile model files and cards
# --------------------------------------------------------------------------------------------
@pytest.fixture
def model_copy(tmp_path):
    import shutil

    from CatheterRLPlannerLib.model.model_io import card_path_for, default_model_path

    source = default_model_path(2)
    target = tmp_path / "m.safetensors"
    shutil.copy(source, target)
    shutil.copy(card_path_for(source), card_path_for(target))
    return target


def _edit_card(model_path, change):
    from CatheterRLPlannerLib.model.model_io import card_path_for

    card_path = card_path_for(model_path)
    card = json.loads(card_path.read_text(encoding="utf-8"))
    card = change(card)
    card_path.write_text(json.dumps(card), encoding="utf-8")


@pytest.mark.parametrize("change, message", [
    (lambda c: {k: v for k, v in c.items() if k != "config"}, "holds no training config"),
    (lambda c: [c], "holds no training config"),
    (lambda c: {**c, "config": {**c["config"], "network": {**c["config"]["network"], "fc_size": 10_000_000}}},
     "fc_size must be in"),
    (lambda c: {**c, "config": {**c["config"], "network": {**c["config"]["network"], "fc_size": 64}}},
     "has shape"),
    (lambda c: {**c, "config": {**c["config"], "network": {**c["config"]["network"], "depth": 9}}},
     "unknown network settings: depth"),
    (lambda c: {**c, "config": {**c["config"], "env": {**c["config"]["env"], "colour": "blue"}}},
     "unknown env settings: colour"),
    (lambda c: {**c, "config": {**c["config"], "env": {**c["config"]["env"], "clearance_clip_mm": "far"}}},
     "clearance_clip_mm must be a finite number"),
    (lambda c: {**c, "config": {**c["config"], "map_source": "moon"}}, "map_source must be"),
    (lambda c: {**c, "config": {**c["config"], "grid_spacing_mm": -2}}, "grid_spacing_mm must be positive"),
    (lambda c: {**c, "config": {**c["config"], "catheter_diameters_mm": [0, 3]}}, "catheter_diameters_mm must be"),
])
def test_a_hostile_model_card_is_one_line(model_copy, change, message):
    """Everything a planner reads from a card (its model part) is refused when wrong."""
    from CatheterRLPlannerLib.model.model_io import load_model

    _edit_card(model_copy, change)
    with pytest.raises(InputReadError, match=message):
        load_model(model_copy)


@pytest.mark.parametrize("change, message", [
    (lambda c: {**c, "colour": "blue"}, "unknown training settings: colour"),
    (lambda c: {**c, "learning_rate": "fast"}, "learning_rate must be a finite number"),
    (lambda c: {**c, "agents": 10 ** 6}, "agents must be in"),
])
def test_a_cards_training_settings_are_refused_where_training_reads_them(model_copy, change, message):
    """A card's training-only settings are training's (a resumed run reads them back); a planner
    does not read them, and loads the model."""
    from CatheterRLPlannerLib.model.model_io import card_path_for, load_model
    from CatheterRLPlannerLib.training.config import TrainConfig

    card = json.loads(card_path_for(model_copy).read_text(encoding="utf-8"))
    TrainConfig.from_dict(card["config"])                      # the shipped card reads back whole
    with pytest.raises(PlannerInputError, match=message):
        TrainConfig.from_dict(change(card["config"]))
    _edit_card(model_copy, lambda c: {**c, "config": change(c["config"])})
    network, _ = load_model(model_copy)
    assert network is not None


@pytest.mark.parametrize("mutate, message", [
    (lambda t: t.to(torch_module().int64), "is torch.int64"),
    (lambda t: t.half(), "is torch.float16"),
    (lambda t: t * float("nan"), "NaN or infinite"),
])
def test_hostile_model_weights_are_refused(model_copy, mutate, message):
    from safetensors.torch import load_file, save_file

    from CatheterRLPlannerLib.model.model_io import load_model

    tensors = load_file(str(model_copy))
    name = sorted(tensors)[0]
    tensors[name] = mutate(tensors[name]).contiguous()
    save_file(tensors, str(model_copy))
    with pytest.raises(InputReadError, match=message):
        load_model(model_copy)


def torch_module():
    import torch
    return torch


def test_a_fifo_as_a_model_is_refused(model_copy):
    from CatheterRLPlannerLib.model.model_io import load_model

    model_copy.unlink()
    os.mkfifo(model_copy)
    with pytest.raises(InputReadError, match="not a regular file"):
        load_model(model_copy)


# --------------------------------------------------------------------------------------------
# Bad training configs and process faults
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("setting, value, message", [
    ("learning_rate", -1.0, "learning_rate must be positive"),
    ("learning_rate", float("nan"), "learning_rate must be a finite number"),
    ("agents", "two", "agents must be a int"),
    ("train_patients", [], "train_patients is empty"),
    ("checkpoint_minutes", -1, "checkpoint_minutes must be positive"),
    ("holdout_patient", 99, "patient 99 is not in the cohort"),
])
def test_bad_training_configs_are_refused_before_anything_runs(tmp_path, capsys, setting, value, message):
    config = tmp_path / "config.json"
    config.write_text(json.dumps({setting: value}), encoding="utf-8")
    out = tmp_path / "run"
    code = main(["train", "--config", str(config), "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1, err
    assert not (out / "model.safetensors").exists()


def test_an_empty_or_pickled_checkpoint_is_refused_without_unpickling_advice(tmp_path):
    import torch

    from conftest import small_training_config
    from CatheterRLPlannerLib.training.ga3c import CHECKPOINT_NAME, GA3C

    config = small_training_config(agents=1, envs_per_agent=4)
    shm_before = set(os.listdir("/dev/shm"))
    for payload, message in (({}, "not a checkpoint of this trainer"), (Path, "is not unpickled")):
        run = tmp_path / f"run_{message[:6].strip()}"
        run.mkdir()
        torch.save(payload, run / CHECKPOINT_NAME)
        with pytest.raises(InputReadError, match=message) as caught:
            GA3C(config, run, resume=True, progress=False)
        assert "weights_only=False" not in str(caught.value)
    assert set(os.listdir("/dev/shm")) - shm_before == set(), "a refused run leaves no shared memory"


# --------------------------------------------------------------------------------------------
# Output folders of runs: replaced whole, never mixed with an earlier run
# --------------------------------------------------------------------------------------------
def test_a_second_run_leaves_no_stale_file_and_an_interrupted_one_changes_nothing(tmp_path):
    from CatheterRLPlannerLib.io_utils import output_folder

    out = tmp_path / "run"
    with output_folder(out) as work:
        for pair in range(5):
            (work / f"pair{pair}.json").write_text("5-pair run", encoding="utf-8")
    with output_folder(out) as work:
        for pair in range(2):
            (work / f"pair{pair}.json").write_text("2-pair run", encoding="utf-8")
    assert sorted(p.name for p in out.iterdir()) == ["pair0.json", "pair1.json", "run.json"]
    with pytest.raises(KeyboardInterrupt):
        with output_folder(out) as work:
            (work / "pair0.json").write_text("interrupted", encoding="utf-8")
            raise KeyboardInterrupt
    assert (out / "pair0.json").read_text(encoding="utf-8") == "2-pair run"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


def test_evaluate_refuses_an_unknown_fold_and_a_file_as_out_before_running(tmp_path, capsys):
    code = main(["evaluate", "--dim", "2", "--folds", "99", "--pairs", "1", "--out", str(tmp_path / "e")])
    assert code == 2 and "no patient of the cohort" in capsys.readouterr().err
    target = tmp_path / "a_file"
    target.write_text("x", encoding="utf-8")
    code = main(["evaluate", "--dim", "2", "--folds", "7", "--pairs", "1", "--planners", "astar", "--out", str(target)])
    assert code == 2 and "not a folder" in capsys.readouterr().err
    assert target.read_text(encoding="utf-8") == "x" and not (tmp_path / "e").exists()


def _children(pid: int) -> set[int]:
    found = set()
    for task in Path(f"/proc/{pid}/task").iterdir():
        children = (task / "children").read_text(encoding="utf-8").split() if (task / "children").exists() else []
        found.update(int(c) for c in children)
    return found


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text(encoding="utf-8").split(")")[-1].split()[0]
    except FileNotFoundError:
        return False
    return state != "Z"


def test_a_killed_trainer_leaves_no_agents_and_no_shared_memory(tmp_path):
    """SIGKILL the training process itself: its agent processes die with it and /dev/shm is cleaned."""
    config = tmp_path / "config.json"
    config.write_text(json.dumps({"map_source": "synthetic", "synthetic_shape": [32, 32], "agents": 2,
                                  "envs_per_agent": 64, "total_steps": 10 ** 9, "eval_episodes": 0,
                                  "env": {"ndim": 2, "start_region": "free", "target_region": "free",
                                          "max_steps": 100}}), encoding="utf-8")
    shm_before = set(os.listdir("/dev/shm"))
    process = subprocess.Popen(CLI + ["train", "--config", str(config), "--out", str(tmp_path / "run"), "--quiet"],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    agents: set[int] = set()
    deadline = time.time() + 120
    while time.time() < deadline and not (tmp_path / "run" / "progress.csv").exists():
        agents = {pid for pid in _children(process.pid)
                  if "ga3c" in Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace")
                  or "multiprocessing" in Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace")}
        time.sleep(0.5)
    assert len(agents) >= 2, "the trainer did not start its agents"
    process.send_signal(signal.SIGKILL)
    process.wait()
    deadline = time.time() + 20
    while time.time() < deadline and any(_alive(pid) for pid in agents):
        time.sleep(0.2)
    assert not any(_alive(pid) for pid in agents), "agents outlived their trainer"
    deadline = time.time() + 20
    while time.time() < deadline and set(os.listdir("/dev/shm")) - shm_before:
        time.sleep(0.2)
    assert set(os.listdir("/dev/shm")) - shm_before == set()


def test_partial_checkpoints_are_removed_and_progress_is_trimmed_on_resume(tmp_path):
    import csv

    from conftest import small_training_config
    from CatheterRLPlannerLib.training.ga3c import GA3C

    run = tmp_path / "run"
    GA3C(small_training_config(total_steps=20_000), run, progress=False).train()
    (run / ".checkpoint-abc123.pt").write_bytes(b"half a checkpoint")
    with open(run / "progress.csv", newline="", encoding="utf-8") as handle:
        rows = list(csv.DictReader(handle))
    fields = list(rows[0])
    late = dict(rows[-1], env_steps=str(10 ** 9), wall_time_s="99999")
    with open(run / "progress.csv", "a", newline="", encoding="utf-8") as handle:
        csv.DictWriter(handle, fieldnames=fields).writerow(late)
    resumed = GA3C(small_training_config(total_steps=40_000), run, resume=True, progress=False)
    assert not (run / ".checkpoint-abc123.pt").exists()
    with open(run / "progress.csv", newline="", encoding="utf-8") as handle:
        steps = [float(row["env_steps"]) for row in csv.DictReader(handle)]
    assert steps == sorted(steps) and max(steps) <= resumed.counters["env_steps"]


# --------------------------------------------------------------------------------------------
# Fuzzing the readers and loaders (bounded)
# --------------------------------------------------------------------------------------------
from hypothesis import HealthCheck, given, settings, strategies as st  # noqa: E402


@pytest.fixture(scope="module")
def fuzz_sources(tmp_path_factory):
    from CatheterRLPlannerLib.anatomy.synthetic import synthetic_map

    root = tmp_path_factory.mktemp("fuzz")
    grid = synthetic_map((12, 10, 8), seed=1, catheter_radius_mm=0.5)
    save_grid(grid, root / "grid")
    image = sitk.GetImageFromArray(np.random.default_rng(0).normal(100, 10, (8, 9, 10)).astype(np.float32))
    sitk.WriteImage(image, str(root / "image.nii.gz"), True)
    return {"grid": root / "grid", "grid_files": {p.name: p.read_bytes() for p in (root / "grid").iterdir()},
            "image": (root / "image.nii.gz").read_bytes(), "image_array": sitk.GetArrayFromImage(image),
            "digest": _grid_digest(root / "grid")}


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(name=st.sampled_from(["occupancy.nrrd", "clearance_mm.nrrd", "labels.nrrd", "grid.json"]),
       kind=st.sampled_from(["flip", "truncate"]), where=st.floats(0, 1), bit=st.integers(0, 7))
def test_fuzzed_grid_folders_load_identically_or_are_refused(fuzz_sources, tmp_path_factory, name, kind, where, bit):
    folder = tmp_path_factory.mktemp("case")
    for file_name, data in fuzz_sources["grid_files"].items():
        if file_name == name:
            position = min(int(where * len(data)), len(data) - 1)
            data = (data[:position] + bytes([data[position] ^ (1 << bit)]) + data[position + 1:] if kind == "flip"
                    else data[:position])
        (folder / file_name).write_bytes(data)
    try:
        digest = _grid_digest(folder)
    except InputReadError:
        return
    assert digest == fuzz_sources["digest"]


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(kind=st.sampled_from(["flip", "truncate"]), where=st.floats(0, 1), bit=st.integers(0, 7))
def test_fuzzed_compressed_images_read_identically_or_are_refused(fuzz_sources, tmp_path_factory, kind, where, bit):
    from CatheterRLPlannerLib.errors import InvalidImageError

    data = fuzz_sources["image"]
    position = min(int(where * len(data)), len(data) - 1)
    data = (data[:position] + bytes([data[position] ^ (1 << bit)]) + data[position + 1:] if kind == "flip"
            else data[:position])
    path = tmp_path_factory.mktemp("image") / "image.nii.gz"
    path.write_bytes(data)
    try:
        image = read_image(path, "T1")
    except (InputReadError, InvalidImageError):
        return
    # The gzip CRC guards the data; a flip in the NIfTI header may change its geometry fields only.
    assert np.array_equal(sitk.GetArrayFromImage(image), fuzz_sources["image_array"])


def test_nan_in_a_nifti_is_refused_although_simpleitk_reads_it_as_zero(tmp_path):
    import nibabel as nib

    from CatheterRLPlannerLib.errors import InvalidImageError

    values = np.ones((6, 6, 6), np.float32)
    values[2, 3, 4] = np.nan
    path = tmp_path / "t1.nii.gz"
    nib.save(nib.Nifti1Image(values, np.eye(4)), str(path))
    assert not np.isnan(sitk.GetArrayFromImage(sitk.ReadImage(str(path)))).any()   # the silent reading
    with pytest.raises(InvalidImageError, match="1 NaN or infinite voxels"):
        read_image(path, "T1")


def test_a_grid_assembled_in_the_api_with_mismatched_arrays_is_refused():
    from CatheterRLPlannerLib.anatomy.grid import OccupancyGrid
    from CatheterRLPlannerLib.errors import PlannerInputError

    occupancy = np.zeros((8, 8, 8), bool)
    matrix = np.eye(4)
    with pytest.raises(PlannerInputError, match="clearance map has shape"):
        OccupancyGrid(occupancy, np.zeros((8, 8, 7), np.float32), {}, matrix, 0.5)
    with pytest.raises(PlannerInputError, match="vessels mask"):
        OccupancyGrid(occupancy, np.zeros((8, 8, 8), np.float32), {"vessels": np.zeros((2, 2), bool)}, matrix, 0.5)
    with pytest.raises(PlannerInputError, match="index_to_ras"):
        OccupancyGrid(occupancy, np.zeros((8, 8, 8), np.float32), {}, np.eye(3), 0.5)


def test_a_training_whose_agents_cannot_run_is_refused_before_it_starts(tmp_path, capsys):
    config = tmp_path / "config.json"
    config.write_text(json.dumps({"map_source": "synthetic", "synthetic_shape": [32, 32], "agents": 2,
                                  "envs_per_agent": 16, "eval_episodes": 0,
                                  "env": {"ndim": 2, "start_region": "entry", "target_region": "free"}}), encoding="utf-8")
    code = main(["train", "--config", str(config), "--out", str(tmp_path / "run"), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and "no reachable entry" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "run" / "model.safetensors").exists()


def test_agents_that_keep_dying_stop_the_run_without_a_model(tmp_path):
    from conftest import small_training_config
    from CatheterRLPlannerLib.errors import TrainingFailedError
    from CatheterRLPlannerLib.training.ga3c import MAX_RESTARTS_WITHOUT_PROGRESS, GA3C

    class DeadProcess:
        pid = -1

        def is_alive(self):
            return False

    trainer = GA3C(small_training_config(agents=2, envs_per_agent=8), tmp_path / "run", progress=False)
    trainer._start_agent = lambda agent_id: None          # the stand-in agents never start
    trainer.processes = [DeadProcess(), DeadProcess()]
    trainer._steps_at_restart, trainer._restarts_without_progress = -1, 0
    try:
        with pytest.raises(TrainingFailedError, match="keep dying"):
            for _ in range(MAX_RESTARTS_WITHOUT_PROGRESS * 2 + 2):
                trainer._restart_dead_agents()
    finally:
        for buffers in trainer.buffers:
            buffers.close(unlink=True)
    assert not (tmp_path / "run" / "model.safetensors").exists()


def test_a_catheter_that_leaves_no_free_voxel_is_an_error():
    from CatheterRLPlannerLib.anatomy.grid import assemble_grid
    from CatheterRLPlannerLib.errors import EmptyMaskError

    vessels = np.zeros((12, 12, 12), bool)
    vessels[::4, ::4, ::4] = True
    empty = np.zeros_like(vessels)
    with pytest.raises(EmptyMaskError, match="leaves no free voxel"):
        assemble_grid({"outside_brain": empty, "vessels": vessels, "cst": empty}, None, np.eye(4), 6.0, {})


def test_progress_rows_written_before_the_first_update_have_every_column(tmp_path):
    """A busy machine can log a window before the trainer's first update: that row still carries the
    loss columns (NaN), so the file's header matches every later row."""
    import csv
    import math

    from conftest import small_training_config
    from CatheterRLPlannerLib.training.ga3c import GA3C
    from CatheterRLPlannerLib.training.trainer import LOSS_FIELDS

    run = GA3C(small_training_config(total_steps=1_000), tmp_path / "run", progress=False)
    row = run._log(None, tmp_path / "progress.csv", 0.0, 0, 1.0)
    assert set(LOSS_FIELDS) <= set(row) and all(math.isnan(row[name]) for name in LOSS_FIELDS)
    with open(tmp_path / "progress.csv", newline="", encoding="utf-8") as handle:
        header = next(csv.reader(handle))
    assert set(LOSS_FIELDS) <= set(header)


def _planned_pair(small_grid_dir, capsys):
    """An entry and target that the default planner joins on the small grid (searched, not assumed)."""
    grid = load_grid(small_grid_dir)
    free = np.argwhere(grid.free & ~grid.masks["entry"])
    centre = free[np.argmin(np.linalg.norm(free - free.mean(axis=0), axis=1))]
    target_text = ",".join(f"{v:.3f}" for v in grid.index_to_ras_points(centre.astype(float)))
    for cell in np.argwhere(grid.masks["entry"])[::7]:
        entry = ",".join(f"{v:.3f}" for v in grid.index_to_ras_points(cell.astype(float)))
        if main(["plan", "--grid", str(small_grid_dir), "--planner", "arcs", "--entry", entry,
                 "--target", target_text, "--kappa-max", "0.05"]) == 0:
            capsys.readouterr()
            return entry, target_text
    pytest.skip("no feasible pair on the small grid")


def test_plan_outputs_never_overwrite_the_commands_inputs(small_grid_dir, tmp_path, capsys):
    entry, target = _planned_pair(small_grid_dir, capsys)
    device = tmp_path / "device.json"
    device.write_text((Path(__file__).resolve().parents[2] / "Resources" / "Devices" / "eden2020.json").read_text(encoding="utf-8"))
    grid_json = (small_grid_dir / "grid.json").read_bytes()
    common = ["plan", "--grid", str(small_grid_dir), "--planner", "arcs", "--entry", entry, "--target", target,
              "--kappa-max", "0.05"]
    for extra, message in ((["--out-steering", str(small_grid_dir / "grid.json")], "inside the grid folder"),
                           (["--device", str(device), "--out-steering", str(device)], "is the --device file"),
                           (["--out", str(tmp_path / "a.mrk.json"), "--out-steering", str(tmp_path / "a.mrk.json")],
                            "name the same file")):
        code = main(common + extra)
        err = capsys.readouterr().err
        assert code == 2 and message in err and len(err.strip().splitlines()) == 1, (extra, err)
    assert (small_grid_dir / "grid.json").read_bytes() == grid_json
    assert load_grid(small_grid_dir).ndim == 3 and json.loads(device.read_text(encoding="utf-8"))["name"] == "eden2020"


def test_two_outputs_are_written_together_or_not_at_all(small_grid_dir, tmp_path, capsys, monkeypatch):
    """A full disk while the steering file is written leaves the curve file as it was, not new."""
    entry, target = _planned_pair(small_grid_dir, capsys)
    curve, steering = tmp_path / "plan.mrk.json", tmp_path / "steer.json"
    curve.write_text("old curve", encoding="utf-8")
    steering.write_text("old steering", encoding="utf-8")
    real_write_text = Path.write_text

    def full_disk(self, text, *args, **kwargs):
        if self.name.startswith(".steer-"):
            raise OSError(28, "No space left on device", str(self))
        return real_write_text(self, text, *args, **kwargs)

    monkeypatch.setattr(Path, "write_text", full_disk)
    code = main(["plan", "--grid", str(small_grid_dir), "--planner", "arcs", "--entry", entry, "--target", target,
                 "--kappa-max", "0.05", "--out", str(curve), "--out-steering", str(steering)])
    err = capsys.readouterr().err
    assert code == 2 and "No space left" in err
    assert str(steering) in err and ".steer-" not in err, err        # the file the user named, not a temporary
    assert curve.read_text(encoding="utf-8") == "old curve" and steering.read_text(encoding="utf-8") == "old steering"
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith((".plan-", ".steer-"))]   # no temporaries


def test_grid_out_never_replaces_a_folder_holding_its_inputs_or_the_users_files(phantom, tmp_path, capsys):
    import shutil
    case = tmp_path / "case"
    case.mkdir()
    for role in ("t1", "tof"):
        shutil.copy(phantom[role], case / Path(phantom[role]).name)
    (case / "grid.json").write_text("{}", encoding="utf-8")          # a folder that only looks like a grid folder
    t1, tof = case / Path(phantom["t1"]).name, case / Path(phantom["tof"]).name
    code = main(["grid", "--t1", str(t1), "--tof", str(tof), "--spacing", "4", "--extent", "120", "--out", str(case)])
    err = capsys.readouterr().err
    assert code == 2 and "inside --out" in err and t1.exists() and tof.exists()
    grid = tmp_path / "grid"
    assert main(["grid", "--t1", str(t1), "--tof", str(tof), "--spacing", "4", "--extent", "120",
                 "--out", str(grid)]) == 0
    (grid / "mynotes.txt").write_text("notes", encoding="utf-8")
    code = main(["grid", "--t1", str(t1), "--tof", str(tof), "--spacing", "4", "--extent", "120", "--out", str(grid)])
    err = capsys.readouterr().err
    assert code == 2 and "mynotes.txt" in err and (grid / "mynotes.txt").read_text(encoding="utf-8") == "notes"
    (grid / "mynotes.txt").unlink()
    assert main(["grid", "--t1", str(t1), "--tof", str(tof), "--spacing", "4", "--extent", "120",
                 "--out", str(grid)]) == 0            # a grid folder of the grid's own files is replaced


def test_run_folders_are_replaced_only_when_they_hold_exactly_an_earlier_run(tmp_path):
    from CatheterRLPlannerLib.errors import PlannerInputError
    from CatheterRLPlannerLib.io_utils import check_output_folder, output_folder

    users = tmp_path / "thesis"
    users.mkdir()
    (users / "run.json").write_text('{"anything": 1}', encoding="utf-8")      # a run.json this program did not write
    (users / "thesis.tex").write_text("chapter 1", encoding="utf-8")
    with pytest.raises(PlannerInputError, match="no earlier run of this program"):
        check_output_folder(users)
    run = tmp_path / "run"
    with output_folder(run, {"command": "test"}) as work:
        (work / "report.md").write_text("report", encoding="utf-8")
        (work / "figures").mkdir()
        (work / "figures" / "a.png").write_bytes(b"png")
    assert json.loads((run / "run.json").read_text(encoding="utf-8"))["files"] == ["figures/a.png", "report.md"]
    check_output_folder(run)                                 # exactly an earlier run: replaceable
    (run / "figures" / "mine.txt").write_text("mine", encoding="utf-8")
    with pytest.raises(PlannerInputError, match="figures/mine.txt"):
        check_output_folder(run)
    assert (users / "thesis.tex").read_text(encoding="utf-8") == "chapter 1"


def test_deeply_nested_or_huge_json_is_one_line(small_grid_dir, tmp_path, capsys):
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 1_000_000, encoding="utf-8")
    entry, target = _free_points(small_grid_dir)
    for argv in (["plan", "--grid", str(small_grid_dir), "--pairs", str(deep)],
                 ["plan", "--grid", str(small_grid_dir), "--entry", entry, "--target", target, "--device", str(deep)],
                 ["train", "--config", str(deep), "--out", str(tmp_path / "run")]):
        code = main(argv)
        err = capsys.readouterr().err
        assert code == 2 and "nested too deeply" in err and len(err.strip().splitlines()) == 1, (argv, err)
    (tmp_path / "folder.json").mkdir()
    code = main(["plan", "--grid", str(small_grid_dir), "--entry", entry, "--target", target,
                 "--device", str(tmp_path / "folder.json")])
    err = capsys.readouterr().err
    assert code == 2 and "is a folder" in err
    from CatheterRLPlannerLib.errors import InputReadError
    from CatheterRLPlannerLib.io_utils import read_json_file
    big = tmp_path / "big.json"
    big.write_bytes(b" " * (3 * 2 ** 20))
    with pytest.raises(InputReadError, match="at most 2 MiB"):
        read_json_file(big, "pairs", max_bytes=2 * 2 ** 20)


@pytest.mark.parametrize("pairs", ["1000000000", "-5", "0"])
def test_evaluate_bounds_its_pairs_before_planning(tmp_path, capsys, pairs):
    code = main(["evaluate", "--dim", "2", "--folds", "7", "--pairs", pairs, "--planners", "arcs",
                 "--out", str(tmp_path / "eval")])
    err = capsys.readouterr().err
    assert code == 2 and "must be an integer in [1, 10,000]" in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "eval").exists()


def test_a_nan_point_is_named_plainly(small_grid_dir, capsys):
    code = main(["plan", "--grid", str(small_grid_dir), "--entry", "nan,0,0", "--target", "0,0,0"])
    err = capsys.readouterr().err
    assert code == 2 and "not a finite point" in err and "np.float64" not in err, err


def test_a_fold_model_that_saw_its_test_patient_is_refused(tmp_path, capsys):
    """A model whose card lists patient 7 among its training maps, given as fold 7's: refused."""
    import shutil
    models = Path(__file__).resolve().parents[2] / "Resources" / "Models" / "folds"
    folder = tmp_path / "models"
    folder.mkdir()
    for suffix in (".safetensors", "_card.json"):         # fold 1's model (trained on 2-7) named as fold 7's
        shutil.copy(models / f"ga3c_steer_2d_fold1{suffix}", folder / f"ga3c_steer_2d_fold7{suffix}")
    code = main(["evaluate", "--dim", "2", "--folds", "7", "--pairs", "2", "--planners", "ga3c",
                 "--model-dir", str(folder), "--out", str(tmp_path / "eval")])
    err = capsys.readouterr().err
    assert code == 2 and "was trained on patient 7" in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "eval").exists()


@pytest.mark.parametrize("field, value", [("t_max", 10 ** 9), ("envs_per_agent", 10 ** 8), ("eval_episodes", 10 ** 12),
                                          ("synthetic_shape", [100_000, 100_000]), ("agents", 10 ** 6)])
def test_training_sizes_are_bounded_before_anything_is_allocated(tmp_path, capsys, field, value):
    config = tmp_path / "config.json"
    config.write_text(json.dumps({field: value}), encoding="utf-8")
    code = main(["train", "--config", str(config), "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert code == 2 and field in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "run").exists()


def test_ga3c_rollouts_are_bounded(small_grid_dir, capsys):
    entry, target = _free_points(small_grid_dir)
    code = main(["plan", "--entry-anywhere", "--grid", str(small_grid_dir), "--planner", "ga3c", "--ga3c-k", "1000000",
                 "--entry", entry, "--target", target])
    err = capsys.readouterr().err
    assert code == 2 and "must be in [1, 4096]" in err, err


@pytest.mark.parametrize("flag, value, message", [("--iterations", "1000000000000", "iteration budget must be in"),
                                                   ("--budget-s", "1e9", "time budget must be in"),
                                                   ("--budget-s", "inf", "time budget must be in")])
def test_the_planning_budgets_are_bounded(small_grid_dir, capsys, flag, value, message):
    """An RRT* with 10^12 iterations ran on with nothing printed (and its tree grew without end)."""
    entry, target = _free_points(small_grid_dir)
    code = main(["plan", "--entry-anywhere", "--grid", str(small_grid_dir), "--planner", "rrtstar", flag, value,
                 "--entry", entry, "--target", target])
    captured = capsys.readouterr()
    assert code == 2 and message in captured.err and captured.out == "", captured.err
    assert len(captured.err.strip().splitlines()) == 1


@pytest.mark.parametrize("planner", ["lattice", "arcs", "astar"])
@pytest.mark.parametrize("step", ["0", "nan"])
def test_a_bad_trajectory_step_is_refused_by_every_planner(small_grid_dir, capsys, planner, step):
    entry, target = _free_points(small_grid_dir)
    code = main(["plan", "--entry-anywhere", "--grid", str(small_grid_dir), "--planner", planner, "--step-mm", step,
                 "--entry", entry, "--target", target])
    err = capsys.readouterr().err
    assert code == 2 and "trajectory step" in err, (planner, step, err)


def test_an_overridden_preset_says_so_in_its_description():
    from CatheterRLPlannerLib.device import load_device
    rigid = load_device("rigid")
    curved = rigid.with_overrides(kappa_max_per_mm=0.014)
    assert "only straight insertions" in curved.description and "Overridden here: kappa_max_per_mm 0.014" in \
        curved.description
    assert rigid.with_overrides(diameter_mm=rigid.diameter_mm) is rigid        # no change, no note


def test_text_files_are_utf8_whatever_locale_the_process_is_in(tmp_path):
    """GDCM (reading DICOM) and Slicer set the process's locale to C, whose text encoding is ASCII:
    the library reads and writes its text files as UTF-8 regardless, so a structures.json naming a
    structure with an accent, or a report with a Greek letter, works after a DICOM series was read."""
    import subprocess
    import sys

    structures = tmp_path / "structures.json"
    structures.write_bytes(json.dumps({"structures": {"noyau caudé": {"centre_ras": [1.0, 2.0, 3.0], "radius_mm": 4.0}}},
                                      ensure_ascii=False).encode("utf-8"))
    code = f"""
import locale, sys
sys.path.insert(0, {str(Path(__file__).resolve().parents[2] / 'CatheterRLPlanner')!r})
locale.setlocale(locale.LC_ALL, "C")
assert locale.getpreferredencoding(False).upper() in ("ANSI_X3.4-1968", "ASCII"), locale.getpreferredencoding(False)
from pathlib import Path
from CatheterRLPlannerLib.anatomy.build import load_structures
from CatheterRLPlannerLib.io_utils import write_together
assert load_structures({str(structures)!r})["noyau caudé"]["radius_mm"] == 4.0
write_together({{Path({str(tmp_path)!r}) / "report.md": "kappa_max κ ≤ 0.014 mm⁻¹"}})
assert Path({str(tmp_path)!r}, "report.md").read_bytes().decode("utf-8").startswith("kappa_max κ")
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env={"PATH": "", "LANG": "C.UTF-8", "PYTHONUTF8": "0"})
    assert out.returncode == 0, out.stderr[-2000:]
