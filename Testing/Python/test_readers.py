"""Every input format the pipeline accepts, and the bad-input errors."""

import numpy as np
import pytest
import SimpleITK as sitk

from CatheterRLPlannerLib.anatomy.geometry import ImageGeometry, array_from_sitk, sitk_from_array
from CatheterRLPlannerLib.anatomy.readers import read_cst, read_image, read_label_image, read_streamlines
from CatheterRLPlannerLib.errors import EmptyMaskError, InputReadError, InvalidImageError

from conftest import DICOM_SERIES_UID, oblique_geometry, write_dicom_series, write_two_series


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
    bad.write_text("", encoding="utf-8")
    with pytest.raises(InputReadError, match="does not exist"):
        read_streamlines(tmp_path / "none.trk")
    with pytest.raises(InputReadError, match="unknown extension"):
        read_streamlines(bad)
    junk = tmp_path / "junk.tck"
    junk.write_bytes(b"garbage")
    with pytest.raises(InputReadError, match="cannot read"):
        read_streamlines(junk)


def _nifti(tmp_path, volume, name="t1.nii.gz"):
    geometry, array = volume
    path = tmp_path / name
    sitk.WriteImage(sitk_from_array(array.astype(np.float32), geometry), str(path))
    return path


def test_a_flipped_byte_in_a_compressed_nifti_is_refused(tmp_path, volume):
    """nibabel stops at the last voxel and never checks the gzip trailer; the reader inflates the
    file to its end, so a byte flipped in the compressed data is refused instead of giving wrong
    voxels. Stored (level 0) deflate blocks keep the flipped file decodable, as a flip in real
    compressed data often is."""
    import gzip
    path = _nifti(tmp_path, volume, "t1.nii")
    raw = path.read_bytes()
    packed = bytearray(gzip.compress(raw, compresslevel=0))
    packed[len(packed) - 200] ^= 0x01                     # inside the voxel data, before the trailer
    damaged = tmp_path / "t1.nii.gz"
    damaged.write_bytes(bytes(packed))
    import nibabel as nib
    assert np.asarray(nib.load(str(damaged)).dataobj).size      # nibabel alone reads it without a word
    with pytest.raises(InputReadError, match="damaged"):
        read_image(damaged, role="T1")


def _patched_nifti(tmp_path, volume, offset, fmt, value):
    """An uncompressed NIfTI-1 with one header field overwritten in place (nibabel would repair it)."""
    import struct
    path = _nifti(tmp_path, volume, "t1.nii")
    data = bytearray(path.read_bytes())
    struct.pack_into("<" + fmt, data, offset, value)
    bad = tmp_path / "bad.nii"
    bad.write_bytes(bytes(data))
    return bad


@pytest.mark.parametrize("pixdim", [float("nan"), 0.0, -1.1])
def test_broken_voxel_sizes_are_refused(tmp_path, volume, pixdim):
    bad = _patched_nifti(tmp_path, volume, 80, "f", pixdim)          # pixdim[1]
    with pytest.raises(InvalidImageError, match="voxel sizes"):
        read_image(bad, role="T1")


def test_an_image_without_orientation_is_refused(tmp_path, volume):
    import struct
    path = _nifti(tmp_path, volume, "t1.nii")
    data = bytearray(path.read_bytes())
    struct.pack_into("<hh", data, 252, 0, 0)                         # qform_code, sform_code
    bad = tmp_path / "bad.nii"
    bad.write_bytes(bytes(data))
    with pytest.raises(InvalidImageError, match="no orientation"):
        read_image(bad, role="T1")


def test_a_trk_cut_at_a_record_boundary_is_refused(tmp_path):
    import nibabel as nib
    lines = [np.array([[0.0, 0, i], [1, 1, i], [2, 2, i]], np.float32) for i in range(10)]
    path = tmp_path / "cst.trk"
    header = {nib.streamlines.Field.VOXEL_TO_RASMM: np.eye(4), nib.streamlines.Field.VOXEL_SIZES: (1.0, 1.0, 1.0),
              nib.streamlines.Field.DIMENSIONS: (50, 50, 50)}
    nib.streamlines.TrkFile(nib.streamlines.Tractogram(lines, affine_to_rasmm=np.eye(4)), header).save(str(path))
    assert len(read_streamlines(path)) == 10
    data = path.read_bytes()
    record = 4 + 3 * 3 * 4                     # n_points, then 3 points of 3 float32
    path.write_bytes(data[:len(data) - 4 * record])
    with pytest.raises(InputReadError, match="holds 6 streamlines but its header declares 10"):
        read_streamlines(path)


def test_an_empty_cst_label_map_is_refused(tmp_path, volume):
    geometry, array = volume
    path = tmp_path / "cst.nii.gz"
    sitk.WriteImage(sitk_from_array(np.zeros_like(array, dtype=np.uint8), geometry), str(path))
    with pytest.raises(EmptyMaskError, match="has no voxel"):
        read_cst(path)


def test_a_dicom_folder_with_two_series_is_refused_unless_one_is_named(tmp_path, volume):
    geometry, array = volume
    folder = write_two_series(tmp_path / "both", array, geometry)
    with pytest.raises(InputReadError, match="holds 2 DICOM series"):
        read_image(folder, "T1")
    chosen = read_image(folder, "T1", series=DICOM_SERIES_UID)
    np.testing.assert_allclose(ImageGeometry.from_sitk(chosen).ijk_to_ras, geometry.ijk_to_ras, atol=1e-3)
    assert chosen.GetMetaData("CatheterRLPlanner_DICOMSeries") == DICOM_SERIES_UID
    with pytest.raises(InputReadError, match="has no series 9.9"):
        read_image(folder, "T1", series="9.9")


def test_a_dicom_series_with_missing_slices_is_refused(tmp_path):
    geometry = oblique_geometry((12, 10, 12), (1.0, 1.0, 1.5), (5.0, -7.0, 3.0), (0.0, 0.0, 15.0))
    array = np.arange(np.prod(geometry.shape), dtype=np.int16).reshape(geometry.shape)
    write_dicom_series(tmp_path / "dicom", array, geometry)
    for k in (4, 5, 6):
        (tmp_path / "dicom" / f"slice{k:03d}.dcm").unlink()
    with pytest.raises(InputReadError, match="not evenly spaced"):
        read_image(tmp_path / "dicom", "T1")
