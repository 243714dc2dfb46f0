"""The no-go anatomy: CSF segmentation against the cohort's reference, the margins along every
feasible path, the midline, the user's own structures, the safest objective."""

import json

import numpy as np
import pytest
import SimpleITK as sitk

from CatheterRLPlannerLib.anatomy import cohort
from CatheterRLPlannerLib.anatomy.geometry import array_from_sitk
from CatheterRLPlannerLib.anatomy.segmentation import brain_mask_from_t1, csf_from_t1
from CatheterRLPlannerLib.anatomy.structures import (NOGO_STRUCTURES, parse_avoid, structure_distances_mm)
from CatheterRLPlannerLib.device import default_device
from CatheterRLPlannerLib.errors import PlannerInputError
from CatheterRLPlannerLib.evaluation.protocol import draw_pairs
from CatheterRLPlannerLib.planning import InvalidProblemError, PlanningProblem, make_planner
from CatheterRLPlannerLib.planning.measure import plan_and_measure


def _dice(a, b) -> float:
    return 2.0 * float((a & b).sum()) / float(a.sum() + b.sum())


@pytest.mark.parametrize("patient_id", [1, 6])
def test_the_t1_csf_matches_the_cohorts_reference(patient_id):
    """The reference is the template's own grey/white-matter CSF carried by the patient's deformation,
    never an input of the segmentation (measured: ventricles 0.899-0.968, sulci 0.752-0.822 on the
    reduced cohort)."""
    patient = cohort.get_patient(patient_id, "reduced")
    image = sitk.ReadImage(str(patient.t1))
    brain = brain_mask_from_t1(image)
    csf = csf_from_t1(image, brain)
    reference = array_from_sitk(sitk.ReadImage(str(patient.csf_reference)))
    assert _dice(csf.ventricles, reference == 1) > 0.88
    assert _dice(csf.sulci, (reference == 2) & brain.mask) > 0.72
    # A control: the ventricles are not simply all dark voxels.
    assert _dice(csf.sulci | csf.ventricles, reference == 1) < 0.4


@pytest.fixture(scope="module")
def grid7():
    return cohort.get_grid(7, spacing_mm=2.0)


@pytest.fixture(scope="module")
def plans7(grid7):
    pairs = draw_pairs(grid7, 12, seed=7)
    out = {}
    for name in ("arcs", "lattice"):
        planner = make_planner(name)
        for objective in ("shortest", "safest"):
            out[name, objective] = [plan_and_measure(planner, PlanningProblem(grid7, e, t, device=default_device(),
                                                                              objective=objective, budget_s=10.0))
                                    for e, t in pairs]
    return out


def test_the_grid_has_the_no_go_anatomy_and_its_margins(grid7):
    counts = grid7.voxel_counts()
    for name in ("ventricles", "sulci", "midline", "vessels", "cst"):
        assert counts[name] > 0, name
    assert grid7.margins_mm["vessels"] == 1.0 and grid7.margins_mm["outside_brain"] == 0.0
    midline = grid7.metadata["anatomy"]["midline"]
    assert midline["target_side"] == "right"          # the default target is the right thalamus
    # Entries lie on the target's side of the midline only.
    plane = midline["plane"]
    entries = grid7.index_to_ras_points(np.argwhere(grid7.masks["entry"]).astype(float))
    assert np.all(entries @ np.asarray(plane["normal_ras"]) - plane["offset_mm"] > 0)


def test_every_feasible_path_keeps_each_structures_margin_and_crosses_nothing(grid7, plans7):
    """Measured independently of the planners' map: the exact distance from the curve to each
    structure's voxel centres (k-d trees), against radius + margin; no curve point in the cohort's
    reference ventricles; none on the far side of the midline."""
    patient = cohort.get_patient(7, "reduced")
    reference = sitk.ReadImage(str(patient.csf_reference))
    ref_array = array_from_sitk(reference)
    from CatheterRLPlannerLib.anatomy.geometry import ImageGeometry
    ref_geometry = ImageGeometry.from_sitk(reference)
    radius = grid7.catheter_radius_mm
    plane = grid7.metadata["anatomy"]["midline"]["plane"]
    feasible = 0
    for measured_list in plans7.values():
        for measured in measured_list:
            if not measured.result.success:
                continue
            feasible += 1
            points = measured.trajectory_ras
            distances = structure_distances_mm(grid7, points)
            for name in NOGO_STRUCTURES:
                if distances.get(name) is not None:
                    # Exactly: the measurement plans again, with margins raised, a path the
                    # interpolated map certifies but the exact distance does not.
                    assert distances[name] >= radius + grid7.margins_mm[name] - 1e-6, (name, distances[name])
            ijk = np.round(ref_geometry.ras_to_ijk_points(points)).astype(int)
            assert not np.any(ref_array[tuple(ijk.T)] == 1)
            assert np.all(points @ np.asarray(plane["normal_ras"]) - plane["offset_mm"] > 0)
    assert feasible >= 8


def test_the_safest_objective_keeps_more_clearance_within_its_length_budget(plans7):
    from scipy.ndimage import map_coordinates

    grid = cohort.get_grid(7, spacing_mm=2.0)
    nogo = grid.nogo_clearance().astype(float)
    for name in ("arcs", "lattice"):
        better = 0
        for short, safe in zip(plans7[name, "shortest"], plans7[name, "safest"]):
            # By exact distance a grazing shortest path may lack its margin where the safest keeps it.
            assert safe.result.success or not short.result.success
            if not short.result.success:
                continue
            low = [map_coordinates(nogo, grid.ras_to_index_points(m.trajectory_ras).T, order=1).min()
                   for m in (short, safe)]
            assert low[1] >= low[0] - 0.1
            assert safe.metrics.length_mm <= 1.2 * short.metrics.length_mm + 1e-6
            better += low[1] > low[0] + 0.2
        if name == "arcs":
            assert better >= 2


def test_a_record_names_the_nearest_structure(plans7):
    record = next(m for m in plans7["arcs", "safest"] if m.result.success).record()
    assert record["nearest_structure"] in NOGO_STRUCTURES
    assert set(record["structure_distance_mm"]) >= {"vessels", "ventricles", "sulci", "midline"}


def test_entry_and_target_in_one_cell_is_one_clear_answer(grid7):
    cell = tuple(int(v) for v in np.argwhere(grid7.masks["target"])[0])
    with pytest.raises(InvalidProblemError, match="same cell"):
        make_planner("arcs").solve(PlanningProblem(grid7, cell, cell, device=default_device()))


def test_avoid_structures_from_a_label_map(tmp_path):
    from CatheterRLPlannerLib.anatomy.build import GridConfig, TargetSpec, build_grid

    patient = cohort.get_patient(7, "reduced")
    targets = sitk.ReadImage(str(patient.targets))
    # The left putamen (label 3) as a user's no-go structure, with its own margin.
    sitk.WriteImage(targets, str(tmp_path / "labels.nii.gz"))
    spec = parse_avoid(f"{tmp_path / 'labels.nii.gz'}:3@2")
    assert spec.labels == (3,) and spec.margin_mm == 2.0
    grid = build_grid(patient.t1, patient.tof, str(patient.cst_streamlines), TargetSpec(name="thalamus_right"),
                      GridConfig(spacing_mm=2.0, avoid=(spec,)), structures_file=patient.structures)
    assert grid.voxel_counts()["avoid"] > 0 and grid.margins_mm["avoid"] == 2.0
    avoid = grid.masks["avoid"]
    from CatheterRLPlannerLib.anatomy.segmentation import distance_to_mask_mm
    near = distance_to_mask_mm(avoid, grid.spacing_mm) < grid.catheter_radius_mm + 2.0
    assert np.all(grid.occupancy[near])
    with pytest.raises(PlannerInputError, match="label 9 has no voxel"):
        build_grid(patient.t1, patient.tof, None, None,
                   GridConfig(spacing_mm=4.0, avoid=(parse_avoid(f"{tmp_path / 'labels.nii.gz'}:9"),)))
    for bad in ("@nan", "@-1"):
        with pytest.raises(PlannerInputError):
            parse_avoid(f"{tmp_path / 'labels.nii.gz'}:3{bad}")
    with pytest.raises(PlannerInputError, match="does not exist"):
        parse_avoid(str(tmp_path / "missing.nii.gz"))


def test_grid_cli_refuses_a_bad_margin_in_one_line(tmp_path, capsys):
    from CatheterRLPlannerLib.cli import main

    for bad in (["--margin", "nan"], ["--margin", "-1"], ["--structure-margin", "vessels=x"],
                ["--structure-margin", "skull=1"]):
        code = main(["grid", "--patient", "7", "--resolution", "reduced", "--spacing", "4", "--out",
                     str(tmp_path / "g"), *bad])
        err = capsys.readouterr().err
        assert code == 2 and len(err.strip().splitlines()) == 1, (bad, err)
        assert not (tmp_path / "g").exists()


def test_the_evaluation_reports_crossings_margins_and_why_pairs_are_unsolvable(tmp_path):
    """The leave-one-out report's clinical section on a held-out patient: no feasible path crosses
    a structure or breaks a margin (by the labels and the cohort's reference), and every pair the
    oracle cannot solve is planned again on the plain grid and given its cause."""
    from CatheterRLPlannerLib.evaluation.protocol import EvaluationConfig, run_evaluation, write_outputs

    config = EvaluationConfig(dim=3, pairs=8, folds=(7,), planners=("arcs", "lattice"), seed=11)
    result = run_evaluation(config)
    feasible = [r for r in result["records"] if r["success"]]
    assert feasible, "no feasible path to check"
    for record in feasible:
        assert record["nogo"] and all(not item["crosses"] and item["keeps_margin"] for item in record["nogo"].values())
        assert record["reference"]["crosses_ventricles"] is False and record["reference"]["crosses_midline"] is False
        assert 0 <= record["entry_angle_deg"] < 90
    nogo = result["summary"]["nogo"]
    assert nogo["planners"]["lattice"]["feasible"] == sum(r["planner"] == "lattice" for r in feasible)
    assert all(count == 0 for count in nogo["planners"]["arcs"]["crossing"].values())
    unsolvable = nogo["unsolvable"]
    assert unsolvable["planned_on_plain_grid"] == unsolvable["pairs"] == sum(
        o["verdict"] != "solvable" for o in result["oracle"])
    assert (unsolvable["plain_solvable"] + unsolvable["plain_unsolvable"] + unsolvable["plain_unknown"]
            + unsolvable["plain_invalid"]) == unsolvable["pairs"]
    for verdict in result["oracle"]:
        cause = verdict.get("nogo_cause")
        if cause and cause["plain_verdict"] == "solvable":
            # A plain path that breaks nothing would have been a solution on the no-go grid too.
            assert cause["crosses"] or cause["within_margin"]
    write_outputs(result, config, tmp_path / "eval")
    report = (tmp_path / "eval" / "report_3d.md").read_text(encoding="utf-8")
    assert "what the feasible paths pass" in report and "Pairs the oracle cannot solve, and why" in report
    # The user's table: one row per pair with its coordinates and the safest feasible path.
    rows = [line for line in report.split("## The plans, pair by pair")[1].split("\n## ")[0].splitlines()
            if line.startswith("| 7 |")]
    assert len(rows) == config.pairs
    from CatheterRLPlannerLib.evaluation.protocol import fold_grid
    grid = fold_grid(7, config)
    for row, verdict in zip(rows, sorted(result["oracle"], key=lambda o: o["pair"])):
        cells = [cell.strip() for cell in row.strip("|").split("|")]
        entry_cell = next(r["entry_cell"] for r in result["records"] if r["pair"] == verdict["pair"])
        np.testing.assert_allclose([float(v) for v in cells[2].split(",")],
                                   grid.index_to_ras_points(np.asarray(entry_cell, float)), atol=0.06)
        feasible = [r for r in result["records"] if r["pair"] == verdict["pair"] and r["success"]]
        if feasible:
            best = max(feasible, key=lambda r: r["min_clearance_mm"])
            assert float(cells[7]) == pytest.approx(best["min_clearance_mm"], abs=0.006)
        else:
            assert cells[4].startswith("none")


def test_entries_lie_on_the_convexity_not_at_the_mouth_of_a_fissure(grid7):
    """Every entry is at the surface of the brain's closed hull; a free voxel at the mouth of a deep
    fissure (at the brain's own boundary but far below the hull) is not an entry."""
    from CatheterRLPlannerLib.anatomy.regions import convexity_depth_mm, entry_points_ras, target_point_ras
    from CatheterRLPlannerLib.anatomy.segmentation import distance_to_mask_mm

    brain = ~grid7.masks["outside_brain"]
    hull_depth, tolerance = convexity_depth_mm(brain, grid7.spacing_mm)
    entries = grid7.masks["entry"]
    reach = grid7.catheter_radius_mm + float(grid7.spacing_mm.max())
    assert hull_depth[entries].max() <= reach + 2 * tolerance + 1e-6
    # Free voxels at the brain's boundary deep under the hull exist (fissures, cisterns), and none is an entry.
    depth = distance_to_mask_mm(~brain, grid7.spacing_mm)
    fissure = grid7.free & (depth <= reach) & (hull_depth > 10.0)
    assert fissure.any() and not (fissure & entries).any()
    # No entry a few centimetres from a deep target.
    distances = np.linalg.norm(entry_points_ras(grid7) - target_point_ras(grid7), axis=1)
    assert distances.min() > 30.0
