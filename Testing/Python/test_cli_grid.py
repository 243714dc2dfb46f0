"""`catheter-rl-planner grid` and `cohort` end to end, including every bad-input case."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from CatheterRLPlannerLib.anatomy.grid_io import load_grid
from CatheterRLPlannerLib.cli import main


def run_cli(capsys, *argv):
    code = main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_grid_cli_end_to_end(phantom, tmp_path, capsys):
    out = tmp_path / "grid"
    code, stdout, stderr = run_cli(capsys, "grid", "--t1", phantom["t1"], "--tof", phantom["tof"], "--cst",
                                   phantom["cst"], "--target", "0,-10,0,6", "--spacing", 2, "--extent", 120,
                                   "--catheter-diameter", 3, "--map2d", "--out", out, "--json")
    assert code == 0, stderr
    summary = json.loads(stdout)
    assert summary["shape"] == [60, 60, 60] and summary["spacing_mm"] == [2.0, 2.0, 2.0]
    assert summary["catheter_radius_mm"] == 1.5
    assert summary["voxel_counts"]["vessels"] > 0 and summary["voxel_counts"]["cst"] > 0
    assert summary["voxel_counts"]["target"] > 0 and summary["voxel_counts"]["entry"] > 0
    assert summary["inputs"]["t1"] == str(phantom["t1"])
    assert np.asarray(summary["ijk_to_ras"]).shape == (4, 4)
    assert {p.name for p in out.iterdir()} == {"occupancy.nrrd", "clearance_mm.nrrd", "labels.nrrd", "grid.json",
                                               "nogo_clearance_mm.nrrd", "map2d"}
    assert json.loads((out / "grid.json").read_text(encoding="utf-8"))["voxel_counts"] == summary["voxel_counts"]
    grid = load_grid(out)
    assert grid.occupancy.sum() == summary["voxel_counts"]["occupied"]
    assert load_grid(out / "map2d").ndim == 2


def test_grid_cli_user_thresholds_are_recorded(phantom, tmp_path, capsys):
    code, stdout, _ = run_cli(capsys, "grid", "--t1", phantom["t1"], "--tof", phantom["tof"], "--t1-threshold", 100,
                              "--tof-threshold", 200, "--spacing", 4, "--extent", 120, "--out", tmp_path / "g", "--json")
    assert code == 0
    thresholds = json.loads(stdout)["thresholds"]
    assert thresholds == {"t1": 100.0, "t1_automatic": False, "tof": 200.0, "tof_automatic": False}


BAD_CASES = {
    "missing_file": (["--t1", "{tmp}/nope.nii.gz"], "does not exist"),
    "unreadable": (["--t1", "{tmp}/junk.nii.gz"], "cannot read T1"),
    "nan": (["--tof", "{tmp}/nan.nrrd"], "NaN"),
    "tof_threshold_empty": (["--tof-threshold", "1e9"], "leaves no vessel"),
    "t1_threshold_empty": (["--t1-threshold", "1e9"], "leaves no brain"),
    "no_overlap": (["--tof", "{tmp}/far.nrrd"], "do not overlap"),
    "target_outside": (["--target", "900,0,0"], "outside the grid"),
    "unknown_target": (["--target", "amygdala"], "neither a file"),
    "bad_spacing": (["--spacing", "0"], "spacing must be positive"),
}


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_grid_cli_bad_input_one_line_exit_2_no_output(phantom, tmp_path, capsys, case):
    import SimpleITK as sitk
    (tmp_path / "junk.nii.gz").write_bytes(b"junk")
    tof = sitk.ReadImage(str(phantom["tof"]))
    values = sitk.GetArrayFromImage(tof)
    values[1, 2, 3] = np.nan
    nan_image = sitk.GetImageFromArray(values)
    nan_image.CopyInformation(tof)
    sitk.WriteImage(nan_image, str(tmp_path / "nan.nrrd"))
    tof.SetOrigin((800.0, 800.0, 800.0))
    sitk.WriteImage(tof, str(tmp_path / "far.nrrd"))

    overrides, message = BAD_CASES[case]
    args = {"--t1": str(phantom["t1"]), "--tof": str(phantom["tof"]), "--spacing": "4", "--extent": "120"}
    for flag, value in zip(overrides[::2], overrides[1::2]):
        args[flag] = value.format(tmp=tmp_path)
    out = tmp_path / "out"
    argv = ["grid", *[x for pair in args.items() for x in pair], "--out", str(out)]
    code, stdout, stderr = run_cli(capsys, *argv)
    assert code == 2
    assert message in stderr
    assert len(stderr.strip().splitlines()) == 1 and "Traceback" not in stderr
    assert not out.exists()


def test_argument_errors_exit_2(capsys):
    with pytest.raises(SystemExit) as raised:
        main(["grid", "--t1", "x"])
    assert raised.value.code == 2
    assert "required: --out" in capsys.readouterr().err


def test_failed_save_leaves_no_partial_files(phantom, tmp_path, monkeypatch):
    import nrrd
    from CatheterRLPlannerLib.anatomy.build import GridConfig, build_grid
    from CatheterRLPlannerLib.anatomy.grid_io import save_grid
    grid = build_grid(phantom["t1"], phantom["tof"], None, None, GridConfig(spacing_mm=4.0, extent_mm=120.0))
    real_write = nrrd.write
    calls = []

    def failing_write(path, *args, **kwargs):
        # The files are written by two threads: fail one named file, whatever the order.
        calls.append(path)
        real_write(path, *args, **kwargs)
        if Path(path).name == "clearance_mm.nrrd":
            raise OSError(28, "No space left on device")

    monkeypatch.setattr(nrrd, "write", failing_write)
    out = tmp_path / "out"
    out.mkdir()
    with pytest.raises(OSError):
        save_grid(grid, out / "g")
    assert sorted(p.name for p in out.iterdir()) == [], "a failed save leaves nothing, not even a temporary"
    # Over an earlier grid, a failed save leaves the earlier grid whole and loadable.
    from CatheterRLPlannerLib.anatomy.grid_io import load_grid
    monkeypatch.setattr(nrrd, "write", real_write)
    old = build_grid(phantom["t1"], phantom["tof"], None, None, GridConfig(spacing_mm=6.0, extent_mm=120.0))
    save_grid(old, out / "g")
    calls.clear()
    monkeypatch.setattr(nrrd, "write", failing_write)
    with pytest.raises(OSError):
        save_grid(grid, out / "g")
    assert sorted(p.name for p in out.iterdir()) == ["g"]
    assert load_grid(out / "g").shape == old.shape


def test_console_script_and_patient_shortcut(cohort_root, tmp_path):
    env = {**os.environ, "CATHETER_RL_PLANNER_CACHE": str(cohort_root)}
    out = tmp_path / "g"
    result = subprocess.run([sys.executable, "-m", "CatheterRLPlannerLib.cli", "grid", "--patient", "2",
                             "--resolution", "reduced", "--spacing", "2", "--out", str(out), "--json"],
                            capture_output=True, text=True, env=env, timeout=300)
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    assert summary["shape"] == [128, 128, 128]
    assert summary["voxel_counts"]["target"] > 0
    assert summary["inputs"]["target"] == "structure 'thalamus_right'"
    assert summary["inputs"]["cst"].endswith("cst.tck")


def _label_file(phantom, path, shift_mm=0.0, value=4):
    """A label map on the phantom T1's geometry (a block of ``value``), optionally shifted away."""
    import SimpleITK as sitk
    t1 = sitk.ReadImage(str(phantom["t1"]))
    labels = np.zeros(sitk.GetArrayFromImage(t1).shape, np.uint8)
    centre = np.array(labels.shape) // 2
    labels[tuple(slice(c - 3, c + 3) for c in centre)] = value
    image = sitk.GetImageFromArray(labels)
    image.CopyInformation(t1)
    image.SetOrigin(tuple(o + shift_mm for o in t1.GetOrigin()))
    sitk.WriteImage(image, str(path))
    return path


@pytest.mark.parametrize("case", ["avoid_no_overlap", "avoid_missing_label", "margin_negative", "margin_nan",
                                  "entry_zone_empty", "entry_zone_bad"])
def test_no_go_and_entry_zone_bad_input_one_line_exit_2_nothing_written(phantom, tmp_path, capsys, case):
    labels = _label_file(phantom, tmp_path / "labels.nii.gz")
    far = _label_file(phantom, tmp_path / "far.nii.gz", shift_mm=900.0)
    extra, message = {
        "avoid_no_overlap": (["--avoid", far], "overlap"),
        "avoid_missing_label": (["--avoid", f"{labels}:7"], "7"),
        "margin_negative": (["--margin", "-0.5"], "margin"),
        "margin_nan": (["--structure-margin", "vessels=nan"], "margin"),
        # Far below the convexity: inside the grid, but no entry voxel lies within 5 mm of it.
        "entry_zone_empty": (["--entry-zone", "0,0,-40,5"], "the nearest entry voxel is at RAS"),
        "entry_zone_bad": (["--entry-zone", "0,0,40,-1"], "positive radius"),
    }[case]
    out = tmp_path / "out"
    code, stdout, stderr = run_cli(capsys, "grid", "--t1", phantom["t1"], "--tof", phantom["tof"], "--target",
                                   "0,-10,0,6", "--spacing", 4, "--extent", 120, *extra, "--out", out)
    assert code == 2 and message in stderr, stderr
    assert len(stderr.strip().splitlines()) == 1 and "Traceback" not in stderr
    assert not out.exists() and stdout == ""


def test_an_entry_zone_restricts_the_entry_region_and_info_lists_it(phantom, tmp_path, capsys):
    whole, zoned = tmp_path / "whole", tmp_path / "zoned"
    common = ["--t1", phantom["t1"], "--tof", phantom["tof"], "--target", "0,-10,0,6", "--spacing", 4,
              "--extent", 120]
    assert run_cli(capsys, "grid", *common, "--out", whole)[0] == 0
    code, stdout, _ = run_cli(capsys, "info", "--grid", whole, "--json")
    listing = json.loads(stdout)
    assert code == 0 and listing["entry_voxels"] > 20 and len(listing["entry_examples"]) == 8
    centre = np.array(listing["entry_examples"][0]["entry_ras"])
    assert run_cli(capsys, "grid", *common, "--entry-zone", ",".join(map(str, centre)) + ",12", "--out", zoned)[0] == 0
    grid = load_grid(zoned)
    points = grid.index_to_ras_points(np.argwhere(grid.masks["entry"]))
    assert 0 < len(points) < listing["entry_voxels"]
    assert np.linalg.norm(points - centre, axis=1).max() <= 12 + 1e-6
    # Every zoned entry was an entry of the whole region too.
    whole_grid = load_grid(whole)
    assert whole_grid.masks["entry"][grid.masks["entry"]].all()
    code, stdout, _ = run_cli(capsys, "info", "--grid", zoned)
    assert code == 0 and "within 12 mm of RAS" in stdout and "plan --entry" in stdout
    # The listed entries and the grid's target plan without --target.
    target = listing["target_ras"]
    assert whole_grid.masks["target"][tuple(np.round(whole_grid.ras_to_index_points(np.array(target))).astype(int))]
    entry = ",".join(str(v) for v in listing["entry_examples"][0]["entry_ras"])
    code, stdout, stderr = run_cli(capsys, "plan", "--grid", whole, "--planner", "arcs", "--entry", entry, "--json",
                                   "--kappa-max", "0.05")
    payload = json.loads(stdout)
    assert code in (0, 1) and payload["ends"]["target_given_ras"] == pytest.approx(target), stderr


def test_info_lists_a_patients_named_targets(capsys):
    code, stdout, _ = run_cli(capsys, "info", "--patient", 7, "--resolution", "reduced")
    assert code == 0 and "thalamus_right" in stdout and "stn_left" in stdout and "default thalamus_right" in stdout
    code, stdout, _ = run_cli(capsys, "info", "--patient", 7, "--resolution", "reduced", "--json")
    assert set(json.loads(stdout)["targets"]) >= {"thalamus_left", "thalamus_right", "putamen_left"}


def test_grid_cli_reads_the_named_series_of_a_dicom_folder_and_records_it(phantom, tmp_path, capsys):
    import SimpleITK as sitk
    from CatheterRLPlannerLib.anatomy.geometry import ImageGeometry, array_from_sitk
    from conftest import DICOM_SERIES_UID, write_two_series

    t1 = sitk.ReadImage(str(phantom["t1"]))
    folder = write_two_series(tmp_path / "t1_dicom", array_from_sitk(t1).astype(np.int16), ImageGeometry.from_sitk(t1))
    common = ["grid", "--t1", folder, "--tof", phantom["tof"], "--cst", phantom["cst"], "--spacing", 4,
              "--extent", 120, "--target", "0,-10,0,6"]
    code, stdout, stderr = run_cli(capsys, *common, "--out", tmp_path / "refused")
    assert code == 2 and stdout == ""
    assert len(stderr.strip().splitlines()) == 1
    assert "holds 2 DICOM series" in stderr and DICOM_SERIES_UID in stderr and "shifted" in stderr
    assert "--t1-series" in stderr
    assert not (tmp_path / "refused").exists()
    code, stdout, stderr = run_cli(capsys, *common, "--t1-series", DICOM_SERIES_UID, "--out", tmp_path / "g", "--json")
    assert code == 0, stderr
    summary = json.loads(stdout)
    assert summary["inputs"]["t1"] == f"{folder} (DICOM series {DICOM_SERIES_UID})"
    # The brain where the NIfTI puts it: the shifted series would move it 20 mm to the right.
    reference = run_cli(capsys, *common[:2], phantom["t1"], *common[3:], "--out", tmp_path / "n", "--json")
    assert reference[0] == 0
    np.testing.assert_allclose(summary["brain_centroid_ras"], json.loads(reference[1])["brain_centroid_ras"], atol=0.05)


def test_plan_and_access_take_a_structure_named_in_the_grid(tmp_path, capsys):
    out = tmp_path / "g"
    code, _, stderr = run_cli(capsys, "grid", "--patient", 7, "--resolution", "reduced", "--spacing", 2, "--out", out)
    assert code == 0, stderr
    code, stdout, _ = run_cli(capsys, "info", "--grid", out, "--json")
    listing = json.loads(stdout)
    assert {"thalamus_right", "putamen_right"} <= set(listing["structures"])
    entry = ",".join(str(v) for v in listing["entry_examples"][0]["entry_ras"])
    by_name = run_cli(capsys, "plan", "--grid", out, "--entry", entry, "--target", "thalamus_right", "--planner", "arcs",
                      "--json")
    default = run_cli(capsys, "plan", "--grid", out, "--entry", entry, "--planner", "arcs", "--json")
    # The grid's own target by name is its target region's point, as without --target.
    assert json.loads(by_name[1])["ends"] == json.loads(default[1])["ends"]
    # Another structure by name is its centre (here inside the CST's margin, and refused as such).
    code, stdout, stderr = run_cli(capsys, "plan", "--grid", out, "--entry", entry, "--target", "putamen_right",
                                   "--planner", "arcs", "--json")
    centre = listing["structures"]["putamen_right"]["centre_ras"]
    if code == 2:
        assert "target RAS (" + ", ".join(f"{v:.2f}" for v in centre) + ")" in stderr
    else:
        np.testing.assert_allclose(json.loads(stdout)["ends"]["target_given_ras"], centre, atol=1e-3)
    for command in (["plan", "--entry", entry], ["access", "--out", tmp_path / "a"]):
        code, stdout, stderr = run_cli(capsys, command[0], "--grid", out, *command[1:], "--target", "hippocampus")
        assert code == 2 and stdout == "" and len(stderr.strip().splitlines()) == 1
        assert "'hippocampus' is neither R,A,S nor a structure of the grid" in stderr and "thalamus_right" in stderr
    assert not (tmp_path / "a").exists()
