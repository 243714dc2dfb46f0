"""The occupancy grid: clearance, margin, regions, 2D slices, save/load."""

import json

import numpy as np
import pytest

from CatheterRLPlannerLib.anatomy.geometry import ImageGeometry
from CatheterRLPlannerLib.anatomy.build import GridConfig, TargetSpec, build_grid, parse_target
from CatheterRLPlannerLib.anatomy.grid import assemble_grid
from CatheterRLPlannerLib.anatomy.grid_io import load_grid, save_grid
from CatheterRLPlannerLib.errors import (InObstacleError, InputReadError, NoOverlapError, OutsideGridError,
                                         PlannerInputError)


def box_grid(obstacle_cells, shape=(21, 21, 21), spacing=(1.0, 1.0, 1.0), radius=1.25):
    outside = np.zeros(shape, bool)
    vessels = np.zeros(shape, bool)
    for cell in obstacle_cells:
        vessels[cell] = True
    matrix = np.diag(list(spacing) + [1.0])
    return assemble_grid({"outside_brain": outside, "vessels": vessels, "cst": np.zeros(shape, bool)}, None,
                         matrix, radius, {})


def test_exact_clearance_around_a_single_obstacle_voxel():
    grid = box_grid([(10, 10, 10)], spacing=(0.5, 1.0, 2.0))
    i, j, k = np.indices(grid.shape)
    expected = np.sqrt(((i - 10) * 0.5) ** 2 + ((j - 10) * 1.0) ** 2 + ((k - 10) * 2.0) ** 2)
    np.testing.assert_allclose(grid.clearance_mm, expected, atol=1e-4)


def test_exact_clearance_to_a_plane():
    shape = (12, 9, 7)
    grid = box_grid([(0, j, k) for j in range(9) for k in range(7)], shape=shape, spacing=(1.5, 1, 1))
    np.testing.assert_allclose(grid.clearance_mm[:, 4, 3], 1.5 * np.arange(12), atol=1e-4)


@pytest.mark.parametrize("radius, expected_margin", [(0.0, 0), (1.0, 0), (1.25, 6), (1.5, 18), (1.8, 26)])
def test_margin_dilation_by_catheter_radius(radius, expected_margin):
    # Face neighbours sit at 1 mm, edge neighbours at 1.414 mm, corners at 1.732 mm.
    grid = box_grid([(10, 10, 10)], radius=radius)
    assert grid.masks["margin"].sum() == expected_margin
    assert grid.occupancy.sum() == expected_margin + 1
    assert np.all(grid.clearance_mm[grid.free] >= radius)


def phantom_grid(phantom, **overrides):
    config = GridConfig(spacing_mm=2.0, extent_mm=120.0, **overrides)
    return build_grid(phantom["t1"], phantom["tof"], phantom["cst"], TargetSpec(centre_ras=(0, -10, 0), radius_mm=6),
                      config)


def test_build_grid_from_oblique_inputs(phantom):
    grid = phantom_grid(phantom)
    assert grid.shape == (60, 60, 60)
    assert np.allclose(grid.spacing_mm, 2.0)
    ras = grid.index_to_ras_points(np.indices(grid.shape).reshape(3, -1).T).reshape(*grid.shape, 3)
    radius = np.linalg.norm(ras, axis=-1)
    brain = ~grid.masks["outside_brain"]
    # Brain ball r = 40 mm: inside where r < 38, outside where r > 42 (voxel size 2 mm).
    assert brain[radius < 38].all() and not brain[radius > 42].any()
    vessel_axis = np.hypot(ras[..., 0] - 15, ras[..., 1])
    assert grid.masks["vessels"][(vessel_axis < 1.0) & (radius < 35)].all()
    # Conservative resampling may widen it by at most half a grid voxel's diagonal plus one ToF voxel.
    assert not grid.masks["vessels"][vessel_axis > 2.0 + np.sqrt(2) + 0.8 * np.sqrt(2)].any()
    cst_box = (np.abs(ras[..., 0] + 15) <= 2) & (np.abs(ras[..., 1]) <= 2) & (radius < 35)
    assert grid.masks["cst"][cst_box].all()
    target = grid.masks["target"]
    assert target.any() and np.linalg.norm(ras[target] - np.array([0, -10, 0]), axis=1).max() <= 6.0 + 1e-6
    assert not (target & grid.occupancy).any()
    entry = grid.masks["entry"]
    assert entry.any() and not (entry & grid.occupancy).any()
    assert np.all(radius[entry] > 33) and np.all(ras[entry][:, 2] >= grid.metadata["brain_centroid_ras"][2] - 1e-6)
    np.testing.assert_allclose(grid.metadata["brain_centroid_ras"], 0.0, atol=1.0)


def test_cst_from_streamlines_matches_label(phantom, tmp_path):
    import nibabel as nib
    lines = [np.array([[-15.0 + dx, dy, -30.0], [-15.0 + dx, dy, 30.0]]) for dx in (-1, 0, 1) for dy in (-1, 0, 1)]
    path = tmp_path / "cst.tck"
    nib.streamlines.save(nib.streamlines.Tractogram(lines, affine_to_rasmm=np.eye(4)), str(path))
    config = GridConfig(spacing_mm=2.0, extent_mm=120.0, cst_tube_radius_mm=2.0)
    grid = build_grid(phantom["t1"], phantom["tof"], str(path), None, config)
    ras = grid.index_to_ras_points(np.argwhere(grid.masks["cst"]))
    assert len(ras) > 50
    assert np.all(np.hypot(ras[:, 0] + 15, ras[:, 1]) <= 2.0 + np.sqrt(2) + 1e-6)
    assert np.all(np.abs(ras[:, 2]) <= 32.0 + 1e-6)


def test_2d_slice_keeps_geometry(phantom):
    grid = phantom_grid(phantom)
    map2d = grid.slice2d("coronal")
    assert map2d.ndim == 2 and map2d.shape == (60, 60)
    j = grid.shape[1] // 2
    np.testing.assert_array_equal(map2d.masks["vessels"], grid.masks["vessels"][:, j, :])
    for u, v in [(0, 0), (13, 47), (59, 59)]:
        np.testing.assert_allclose(map2d.index_to_ras_points(np.array([u, v])),
                                   grid.index_to_ras_points(np.array([u, j, v])))
    point = grid.index_to_ras_points(np.array([20.3, j, 33.7]))
    np.testing.assert_allclose(map2d.ras_to_index_points(point), [20.3, 33.7], atol=1e-9)
    # Clearance within the plane: never less than the 3D clearance.
    assert np.all(map2d.clearance_mm + 1e-5 >= grid.clearance_mm[:, j, :])
    with pytest.raises(OutsideGridError, match="off the 2D map's plane"):
        map2d.ras_to_cell(point + np.array([0, 5.0, 0]), require_free=False)


def test_save_load_round_trip_with_geometry(phantom, tmp_path):
    import nrrd
    grid = phantom_grid(phantom)
    summary = save_grid(grid, tmp_path / "g")
    assert {p.name for p in (tmp_path / "g").iterdir()} == {"occupancy.nrrd", "clearance_mm.nrrd", "labels.nrrd",
                                                            "nogo_clearance_mm.nrrd", "grid.json"}
    data, header = nrrd.read(str(tmp_path / "g" / "occupancy.nrrd"))
    assert data.dtype == np.uint8 and set(np.unique(data)) <= {0, 1}
    assert header["space"] == "left-posterior-superior"
    np.testing.assert_allclose(np.asarray(header["space origin"]), grid.ijk_to_lps[:3, 3])
    np.testing.assert_allclose(np.asarray(header["space directions"]), grid.ijk_to_lps[:3, :3].T)
    loaded = load_grid(tmp_path / "g")
    np.testing.assert_array_equal(loaded.occupancy, grid.occupancy)
    np.testing.assert_allclose(loaded.clearance_mm, grid.clearance_mm)
    np.testing.assert_allclose(loaded.nogo_clearance_mm, grid.nogo_clearance_mm)
    assert loaded.margins_mm == grid.margins_mm and grid.margins_mm["vessels"] == 1.0
    np.testing.assert_allclose(loaded.index_to_ras, grid.index_to_ras)
    for name in ("margin", "entry", "target"):
        np.testing.assert_array_equal(loaded.masks[name], grid.masks[name])
    on_disk = json.loads((tmp_path / "g" / "grid.json").read_text(encoding="utf-8"))
    assert on_disk["voxel_counts"] == summary["voxel_counts"] and on_disk["shape"] == [60, 60, 60]

    map2d = grid.slice2d()
    save_grid(map2d, tmp_path / "m")
    data, header = nrrd.read(str(tmp_path / "m" / "occupancy.nrrd"))
    assert data.shape == (60, 1, 60)
    loaded2d = load_grid(tmp_path / "m")
    assert loaded2d.ndim == 2
    np.testing.assert_array_equal(loaded2d.occupancy, map2d.occupancy)
    np.testing.assert_allclose(loaded2d.index_to_ras, map2d.index_to_ras)


def test_ras_to_cell_errors(phantom):
    grid = phantom_grid(phantom)
    with pytest.raises(OutsideGridError, match="outside the grid"):
        grid.ras_to_cell([500.0, 0, 0], "entry")
    with pytest.raises(InObstacleError, match="vessels"):
        grid.ras_to_cell([15.0, 0.0, 0.0], "target")
    with pytest.raises(PlannerInputError, match="finite"):
        grid.ras_to_cell([np.nan, 0, 0], "entry")
    cell = grid.ras_to_cell([0.0, -10.0, 0.0], "target")
    assert np.abs(grid.index_to_ras_points(np.array(cell)) - [0.0, -10.0, 0.0]).max() <= 1.0 + 1e-9


def test_inputs_that_do_not_overlap(phantom, tmp_path):
    import SimpleITK as sitk
    tof = sitk.ReadImage(str(phantom["tof"]))
    tof.SetOrigin((900.0, 900.0, 900.0))
    with pytest.raises(NoOverlapError, match="do not overlap"):
        build_grid(phantom["t1"], tof, None, None, GridConfig(spacing_mm=2.0, extent_mm=120.0))


def test_parse_target_forms(tmp_path):
    assert parse_target("1,2,3").centre_ras == (1.0, 2.0, 3.0)
    assert parse_target("1,2,3,4.5").radius_mm == 4.5
    label = tmp_path / "t.nii.gz"
    label.write_bytes(b"")
    spec = parse_target(f"{label}:3")
    assert spec.label_path == str(label) and spec.label_value == 3
    structures = tmp_path / "structures.json"
    structures.write_text(json.dumps({"structures": {"thalamus_left": {"label_file": "t.nii.gz", "label_value": 1}}}), encoding="utf-8")
    assert parse_target("thalamus_left", structures).name == "thalamus_left"
    with pytest.raises(PlannerInputError, match="known structures: thalamus_left"):
        parse_target("amygdala", structures)
    with pytest.raises(PlannerInputError, match="radius must be in"):
        parse_target("1,2,3,-1")


def test_load_grid_rejects_non_grid_folder(tmp_path):
    with pytest.raises(InputReadError, match="no grid.json"):
        load_grid(tmp_path)


def test_ras_to_index_follows_a_changed_index_to_ras():
    from CatheterRLPlannerLib.anatomy.synthetic import synthetic_map

    grid = synthetic_map((16, 16, 16), seed=0)
    point = np.array([[3.0, 4.0, 5.0]])
    assert np.allclose(grid.ras_to_index_points(grid.index_to_ras_points(point)), point)
    grid.index_to_ras = grid.index_to_ras.copy()
    grid.index_to_ras[:3, :3] *= 2.0                  # new spacing: the cached inverse must not be reused
    assert np.allclose(grid.ras_to_index_points(grid.index_to_ras_points(point)), point)
