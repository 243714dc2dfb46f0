"""Where to enter: the accessibility map of every entry candidate for one target (API and CLI)."""

from __future__ import annotations

import json

import nrrd
import numpy as np
import pytest

from CatheterRLPlannerLib.anatomy.grid import assemble_grid
from CatheterRLPlannerLib.anatomy.grid_io import save_grid
from CatheterRLPlannerLib.cli import main
from CatheterRLPlannerLib.errors import PlannerInputError
from CatheterRLPlannerLib.planning import PlanningProblem, make_planner
from CatheterRLPlannerLib.accessibility import access_map
from CatheterRLPlannerLib.planning.access import STAGES
from CatheterRLPlannerLib.planning.measure import plan_and_measure


def _ball_grid(with_entries=True):
    """A 'brain' ball of radius 18 mm (1 mm voxels) with a vessel slab that hides part of its surface."""
    shape = (44, 44, 44)
    ii = np.indices(shape).transpose(1, 2, 3, 0) - 21.5
    outside = np.linalg.norm(ii, axis=-1) > 18
    vessels = np.zeros(shape, bool)
    vessels[8:36, 8:36, 27:29] = True                 # a sheet above the target, under the top of the ball
    vessels[18:26, 18:26, 27:29] = False              # with a hole in its middle
    matrix = np.eye(4)
    matrix[:3, 3] = -21.5
    grid = assemble_grid({"outside_brain": outside, "vessels": vessels, "cst": np.zeros(shape, bool)}, None, matrix,
                         0.5, {}, entry_min_height_mm=None)
    if not with_entries:
        grid.masks["entry"][:] = False
    return grid


def test_the_map_scores_every_entry_as_its_own_plan_would():
    grid = _ball_grid()
    target = (22, 22, 16)
    result = access_map(grid, target, workers=2)
    entries = grid.masks["entry"].sum()
    assert len(result.reachable) == entries and 0 < result.reachable.sum() < entries
    assert np.all(result.min_clearance_mm[result.reachable] >= grid.catheter_radius_mm - 1e-6)
    assert np.isnan(result.min_clearance_mm[~result.reachable]).all()
    one_worker = access_map(grid, target, workers=1)
    np.testing.assert_array_equal(one_worker.reachable, result.reachable)
    rng = np.random.default_rng(0)
    arcs = make_planner("arcs")
    stages = {name: make_planner("arcs", **options) for name, options in STAGES}
    for index in rng.choice(len(result.reachable), 16, replace=False):
        problem = PlanningProblem(grid, tuple(int(v) for v in result.entry_cells[index]), target, objective="shortest")
        # Reached exactly when the whole arcs family reaches it ...
        assert plan_and_measure(arcs, problem).result.success == result.reachable[index]
        if result.reachable[index]:
            # ... by the path of the first stage that succeeds.
            first = next(name for name, planner in stages.items() if planner.solve(problem).success)
            assert result.planner[index] == first
            measured = plan_and_measure(stages[first], problem)
            # Scored by the path's no-go clearance (the brain boundary left out), sampled independently.
            nogo = grid.nogo_clearance()
            cells = np.round(grid.ras_to_index_points(measured.trajectory_ras)).astype(int)
            nearest = nogo[tuple(np.clip(cells, 0, np.array(grid.shape) - 1).T)]
            assert result.min_clearance_mm[index] == pytest.approx(nearest.min(), abs=0.75 * grid.spacing_mm.max())
            assert result.mean_clearance_mm[index] >= result.min_clearance_mm[index]
    # The best entries are ranked by the smallest clearance, then the mean.
    best = result.summary()["best_entries"]
    keys = [(round(b["min_clearance_mm"], 1), b["mean_clearance_mm"]) for b in best]
    assert keys == sorted(keys, reverse=True) and all(len(b["entry_ras"]) == 3 for b in best)
    # The sheet hides the target from the entries above it, except through its hole and round its edge.
    above = [i for i, cell in enumerate(result.entry_cells) if cell[2] >= 29]
    assert above and result.reachable[above].any() and not result.reachable[above].all()


def test_a_started_map_is_the_map_and_one_runs_at_a_time():
    """start_access_map returns while its workers plan (the demo draws meanwhile); its result is
    access_map's, and a second map cannot start while the first is pending."""
    from CatheterRLPlannerLib.accessibility import _WORK, start_access_map

    grid = _ball_grid()
    target = (22, 22, 16)
    pending = start_access_map(grid, target, workers=2)
    with pytest.raises(RuntimeError, match="another access map"):
        start_access_map(grid, target, workers=2)
    started = pending.result()
    assert not _WORK
    direct = access_map(grid, target, workers=1)
    np.testing.assert_array_equal(started.reachable, direct.reachable)
    np.testing.assert_array_equal(started.min_clearance_mm, direct.min_clearance_mm)
    cancelled = start_access_map(grid, target, workers=2)
    cancelled.cancel()
    assert not _WORK
    assert start_access_map(grid, target, workers=1).result().reachable.sum() == direct.reachable.sum()


def test_bad_access_input_is_refused():
    grid = _ball_grid()
    with pytest.raises(PlannerInputError, match="occupied|outside"):
        access_map(grid, (0, 0, 0))
    with pytest.raises(PlannerInputError, match="no free entry candidate"):
        access_map(_ball_grid(with_entries=False), (22, 22, 16))
    with pytest.raises(PlannerInputError, match="fallback"):
        access_map(grid, (22, 22, 16), fallback="astar")


@pytest.fixture
def ball_dir(tmp_path):
    grid = _ball_grid()
    save_grid(grid, tmp_path / "grid")
    return tmp_path / "grid", grid


def test_access_cli_writes_the_map_volumes_and_the_surface(ball_dir, tmp_path, capsys):
    import vtk

    folder, grid = ball_dir
    out = tmp_path / "access"
    target = ",".join(f"{v:.3f}" for v in grid.index_to_ras_points(np.array([[22, 22, 16.0]]))[0])
    assert main(["access", "--grid", str(folder), "--target", target, "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    volume, header = nrrd.read(str(out / "access.nrrd"), index_order="F")
    assert volume.shape == grid.shape
    entry = grid.masks["entry"]
    assert np.all(volume[~entry] == -1)
    assert int((volume[entry] > 0).sum()) == summary["reachable"] and int(entry.sum()) == summary["entries"]
    assert np.all(volume[entry & (volume > 0)] >= grid.catheter_radius_mm - 1e-5)
    reader = vtk.vtkPolyDataReader()
    reader.SetFileName(str(out / "access.vtk"))
    reader.Update()
    model = reader.GetOutput()
    assert model.GetNumberOfPoints() > 100 and model.GetPointData().GetArray("min_clearance_mm") is not None
    assert (out / "access_length_mm.nrrd").exists() and json.loads((out / "access.json").read_text(encoding="utf-8"))["entries"]


@pytest.mark.parametrize("target, message", [("500,0,0", "outside the grid"), ("0,0", "3 comma-separated")])
def test_access_cli_bad_input_is_one_line_exit_2_and_writes_nothing(ball_dir, tmp_path, capsys, target, message):
    folder, _ = ball_dir
    out = tmp_path / "access"
    assert main(["access", "--grid", str(folder), "--target", target, "--out", str(out)]) == 2
    captured = capsys.readouterr()
    assert message in captured.err and len(captured.err.strip().splitlines()) == 1 and captured.out == ""
    assert not out.exists()


def test_access_cli_refuses_a_grid_without_entry_candidates(tmp_path, capsys):
    save_grid(_ball_grid(with_entries=False), tmp_path / "grid")
    out = tmp_path / "access"
    assert main(["access", "--grid", str(tmp_path / "grid"), "--target", "0.5,0.5,-5.5", "--out", str(out)]) == 2
    captured = capsys.readouterr()
    assert "no free entry candidate" in captured.err and len(captured.err.strip().splitlines()) == 1
    assert not out.exists()


_REAL_PLAN_ENTRIES = []


def _die_on_first_chunk(indices):
    import os

    if indices[0] == 0:
        os._exit(3)
    return _REAL_PLAN_ENTRIES[0](indices)


def test_a_worker_that_dies_fails_the_map_instead_of_hanging(monkeypatch):
    """A process pool waits forever for the chunk of a worker that died; the map says so instead."""
    from CatheterRLPlannerLib import accessibility as access

    _REAL_PLAN_ENTRIES[:] = [access._plan_entries]
    monkeypatch.setattr(access, "_plan_entries", _die_on_first_chunk)
    monkeypatch.setattr(access, "_CHUNK", 8)
    grid = _ball_grid()
    pending = access.start_access_map(grid, (22, 22, 16), workers=2)
    with pytest.raises(RuntimeError, match="worker process died"):
        pending.result()
    assert not access._WORK
