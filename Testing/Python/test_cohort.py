"""The generated patient cohort: deterministic, varied, anatomically sensible."""

import json

import numpy as np
import SimpleITK as sitk

from CatheterRLPlannerLib.anatomy import cohort
from CatheterRLPlannerLib.anatomy.geometry import ImageGeometry, array_from_sitk
from CatheterRLPlannerLib.anatomy.build import GridConfig, TargetSpec, build_grid
from CatheterRLPlannerLib.anatomy.readers import read_streamlines


def arrays(files):
    return {name: array_from_sitk(sitk.ReadImage(str(getattr(files, name)))) for name in ("t1", "tof", "cst_label",
                                                                                           "targets")}


def test_same_id_gives_same_patient(tmp_path, reduced_patient):
    again = cohort.generate_patient(2, tmp_path / "again", "reduced")
    first, second = arrays(reduced_patient), arrays(again)
    for name in first:
        np.testing.assert_array_equal(first[name], second[name])
    assert reduced_patient.info["deformation"] == again.info["deformation"]


def test_patients_differ_in_shape_and_vessels(tmp_path, reduced_patient):
    other = cohort.generate_patient(3, tmp_path / "p3", "reduced")
    a, b = reduced_patient.info, other.info
    assert a["deformation"]["scale"] != b["deformation"]["scale"]
    assert a["vessel_length_mm"] != b["vessel_length_mm"]


def test_patient_files_and_geometries(reduced_patient):
    info = reduced_patient.info
    assert info["resolution"] == "reduced" and info["cohort_version"] == cohort.COHORT_VERSION
    tof = ImageGeometry.from_sitk(sitk.ReadImage(str(reduced_patient.tof)))
    t1 = ImageGeometry.from_sitk(sitk.ReadImage(str(reduced_patient.t1)))
    assert tof.is_oblique(), "the ToF is acquired oblique, so resampling is exercised"
    np.testing.assert_allclose(tof.spacing_mm, cohort.RESOLUTIONS["reduced"]["tof"])
    np.testing.assert_allclose(t1.spacing_mm, cohort.RESOLUTIONS["reduced"]["t1"])
    structures = json.loads(reduced_patient.structures.read_text(encoding="utf-8"))
    assert structures["default_target"] in structures["structures"]
    assert set(structures["structures"]) == set(cohort.TARGET_STRUCTURES)
    lines = read_streamlines(reduced_patient.cst_streamlines)
    assert len(lines) == 100                      # 50 real right streamlines + their mirror
    points = np.concatenate(lines)
    assert (points[:, 0] > 0).any() and (points[:, 0] < 0).any()
    assert points[:, 2].max() - points[:, 2].min() > 100, "CST runs from cortex to brainstem"


def test_grid_from_patient_is_anatomically_sensible(reduced_patient):
    grid = build_grid(reduced_patient.t1, reduced_patient.tof, str(reduced_patient.cst_label),
                      TargetSpec(name="thalamus_right"), GridConfig(spacing_mm=2.0),
                      structures_file=reduced_patient.structures)
    counts = grid.voxel_counts()
    brain_voxels = grid.occupancy.size - counts["outside_brain"]
    brain_volume_ml = brain_voxels * 8.0 / 1000.0
    assert 900 < brain_volume_ml < 2000, brain_volume_ml
    assert 0.002 < counts["vessels"] / brain_voxels < 0.05
    assert counts["cst"] > 0 and counts["target"] > 0 and counts["entry"] > 0
    ras = grid.index_to_ras_points(np.argwhere(grid.masks["target"]))
    centre = np.asarray(json.loads(reduced_patient.structures.read_text(encoding="utf-8"))["structures"]["thalamus_right"]["centre_ras"])
    assert np.linalg.norm(ras.mean(axis=0) - centre) < 3.0
    # Speckle artefacts are single ToF voxels: island removal must drop all of them.
    assert grid.metadata["thresholds"]["tof_automatic"]


def test_patient_one_is_the_undeformed_template(tmp_path):
    patient = cohort.generate_patient(1, tmp_path / "p1", "reduced")
    deformation = patient.info["deformation"]
    assert deformation["scale"] == [1.0, 1.0, 1.0] and deformation["wave_amplitudes_mm"] == []


def test_deformation_inverse_is_accurate():
    rng = np.random.default_rng(5)
    deformation = cohort.Deformation.random(rng)
    points = rng.uniform(-70, 70, size=(200, 3))
    np.testing.assert_allclose(deformation.to_template(deformation.to_patient(points)), points, atol=1e-4)
