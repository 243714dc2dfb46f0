"""Every input format the pipeline accepts, and the bad-input errors."""

import numpy as np
import pytest
import SimpleITK as sitk

from CatheterRLPlannerLib.anatomy.geometry import ImageGeometry, array_from_sitk, sitk_from_array
from CatheterRLPlannerLib.anatomy.readers import read_cst, read_image, read_label_image, read_streamlines
from CatheterRLPlannerLib.errors import EmptyMaskError, InputReadError, InvalidImageError

from conftest import oblique_geometry


@pytest.fixture
def volume():
    geometry = oblique_geometry((12, 10, 8), (0.9, 1.1, 2.0), (5.0, -7.0, 3.0), (0.0, 0.0, 15.0))
    array = np.arange(np.prod(geometry.shape), dtype=np.int16).reshape(geometry.shape)
    return geometry, array


@pytest.mark.parametrize("suffix", [".nii.gz", ".nii", ".nrrd", ".mha", ".mhd"])
def test_read_image_formats_keep_geometry(tmp_path, volume, suffix):
    geometry, array = volume
    path = tmp_path / f"image{suffix}"
    sitk.WriteImage(sitk_from_array(array, geometry), str(path))
    image = read_image(path)
    np.testing.assert_array_equal(array_from_sitk(image), array)
    np.testing.assert_allclose(ImageGeometry.from_sitk(image).ijk_to_ras, geometry.ijk_to_ras, atol=1e-4)


def write_dicom_series(folder, array_ijk, geometry):
    """A minimal CT-like DICOM series, one file per k slice, with position and orientation tags."""
    folder.mkdir()
    image = sitk_from_array(array_ijk, geometry)
    direction = image.GetDirection()
    writer = sitk.ImageFileWriter()
    writer.KeepOriginalImageUIDOn()
    series_uid = "1.2.826.0.1.3680043.2.1125.1"
    for k in range(image.GetDepth()):
        slice_image = image[:, :, k]
        position = image.TransformIndexToPhysicalPoint((0, 0, k))
        for tag, value in [("0008|0060", "MR"), ("0020|000e", series_uid), ("0020|000d", series_uid + ".0"),
                           ("0020|0013", str(k + 1)), ("0020|0032", "\\".join(f"{p:.6f}" for p in position)),
                           ("0020|0037", "\\".join(f"{d:.6f}" for d in direction[0:1] + direction[3:4] + direction[6:7]
                                                   + direction[1:2] + direction[4:5] + direction[7:8])),
                           ("0018|0050", f"{image.GetSpacing()[2]:.6f}"),
                           ("0028|0030", f"{image.GetSpacing()[1]:.6f}\\{image.GetSpacing()[0]:.6f}")]:
            slice_image.SetMetaData(tag, value)
        writer.SetFileName(str(folder / f"slice{k:03d}.dcm"))
        writer.Execute(slice_image)


def test_read_dicom_series_folder(tmp_path, volume):
    geometry, array = volume
    write_dicom_series(tmp_path / "dicom", array, geometry)
    image = read_image(tmp_path / "dicom", "T1")
    np.testing.assert_array_equal(array_from_sitk(image), array)
    np.testing.assert_allclose(ImageGeometry.from_sitk(image).ijk_to_ras, geometry.ijk_to_ras, atol=1e-3)


def test_unreadable_and_missing_files(tmp_path):
    with pytest.raises(InputReadError, match="does not exist"):
        read_image(tmp_path / "missing.nii.gz", "T1")
    junk = tmp_path / "junk.nii.gz"
    junk.write_bytes(b"not an image at all")
    with pytest.raises(InputReadError, match="cannot read T1"):
        read_image(junk, "T1")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputReadError, match="no DICOM series"):
        read_image(tmp_path / "empty", "ToF")


def test_nan_image_is_rejected(tmp_path, volume):
    geometry, array = volume
    values = array.astype(np.float32)
    values[3, 4, 5] = np.nan
    path = tmp_path / "nan.nrrd"
    sitk.WriteImage(sitk_from_array(values, geometry), str(path))
    with pytest.raises(InvalidImageError, match="1 NaN"):
        read_image(path, "ToF")


def test_two_dimensional_image_is_rejected(tmp_path):
    path = tmp_path / "flat.mha"
    sitk.WriteImage(sitk.Image([5, 5], sitk.sitkUInt8), str(path))
    with pytest.raises(InvalidImageError, match="2D"):
        read_image(path, "T1")


def test_slicer_segmentation(tmp_path, volume):
    import slicerio
    geometry, _ = volume
    segmentation = slicerio.create_segmentation(geometry.shape, geometry.ijk_to_lps)
    left = np.zeros(geometry.shape, bool)
    left[2:4, 2:4, 2:4] = True
    right = np.zeros(geometry.shape, bool)
    right[3:6, 3:6, 3:6] = True                      # overlaps 'left': a second layer
    slicerio.add_segment(segmentation, left, {"id": "cst_l", "name": "CST left"})
    slicerio.add_segment(segmentation, right, {"id": "cst_r", "name": "CST right"})
    path = tmp_path / "cst.seg.nrrd"
    slicerio.write_segmentation(str(path), segmentation)
    both = read_label_image(path, "CST")
    np.testing.assert_array_equal(array_from_sitk(both) > 0, left | right)
    np.testing.assert_allclose(ImageGeometry.from_sitk(both).ijk_to_ras, geometry.ijk_to_ras, atol=1e-6)
    only_right = read_cst(path, segment_names=["CST right"])
    np.testing.assert_array_equal(array_from_sitk(only_right.mask_image) > 0, right)
    with pytest.raises(EmptyMaskError, match="no segment named"):
        read_cst(path, segment_names=["fornix"])


LINES = [np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.5], [7.0, 9.0, 12.0]]), np.array([[-3.0, 0.0, 1.0], [-2.0, 1.0, 2.0]])]


@pytest.mark.parametrize("suffix", [".trk", ".tck"])
def test_tractography_files(tmp_path, suffix):
    import nibabel as nib
    path = tmp_path / f"cst{suffix}"
    tractogram = nib.streamlines.Tractogram(LINES, affine_to_rasmm=np.eye(4))
    if suffix == ".trk":
        header = {nib.streamlines.Field.VOXEL_TO_RASMM: np.diag([2.0, 2.0, 2.0, 1.0]),
                  nib.streamlines.Field.VOXEL_SIZES: (2.0, 2.0, 2.0), nib.streamlines.Field.DIMENSIONS: (50, 50, 50)}
        nib.streamlines.TrkFile(tractogram, header).save(str(path))
    else:
        nib.streamlines.save(tractogram, str(path))
    lines = read_streamlines(path)
    assert len(lines) == 2
    for got, expected in zip(lines, LINES):
        np.testing.assert_allclose(got, expected, atol=1e-4)


@pytest.mark.parametrize("suffix", [".vtk", ".vtp"])
@pytest.mark.parametrize("space", ["LPS", "RAS"])
def test_vtk_polylines(tmp_path, suffix, space):
    import vtk
    points = vtk.vtkPoints()
    cells = vtk.vtkCellArray()
    flip = np.array([-1.0, -1.0, 1.0]) if space == "LPS" else np.ones(3)
    for line in LINES:
        ids = [points.InsertNextPoint(*(p * flip)) for p in line]
        cells.InsertNextCell(len(ids), ids)
    polydata = vtk.vtkPolyData()
    polydata.SetPoints(points)
    polydata.SetLines(cells)
    writer = vtk.vtkPolyDataWriter() if suffix == ".vtk" else vtk.vtkXMLPolyDataWriter()
    if suffix == ".vtk":
        writer.SetHeader(f"vtk output SPACE={space}")
    writer.SetInputData(polydata)
    path = tmp_path / f"lines{suffix}"
    writer.SetFileName(str(path))
    writer.Write()
    # Legacy .vtk says its space in the header; .vtp has no header, so pass it (Slicer's default is LPS).
    lines = read_streamlines(path, None if suffix == ".vtk" else space)
    for got, expected in zip(lines, LINES):
        np.testing.assert_allclose(got, expected, atol=1e-6)


def test_streamline_errors(tmp_path):
    bad = tmp_path / "x.fib"
    bad.write_text("")
    with pytest.raises(InputReadError, match="does not exist"):
        read_streamlines(tmp_path / "none.trk")
    with pytest.raises(InputReadError, match="unknown extension"):
        read_streamlines(bad)
    junk = tmp_path / "junk.tck"
    junk.write_bytes(b"garbage")
    with pytest.raises(InputReadError, match="cannot read"):
        read_streamlines(junk)
