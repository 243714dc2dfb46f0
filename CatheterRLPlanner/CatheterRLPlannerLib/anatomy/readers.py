"""Readers for the pipeline's inputs: images, label maps, Slicer segmentations and streamlines.

Everything is returned in physical space: SimpleITK images keep their own LPS geometry, and
streamlines are returned as lists of ``(N, 3)`` arrays in RAS millimetres.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import SimpleITK as sitk

from ..errors import EmptyMaskError, InputReadError, InvalidImageError
from .geometry import LPS_TO_RAS, ImageGeometry, array_from_sitk, sitk_from_array

STREAMLINE_SUFFIXES = (".trk", ".tck", ".vtk", ".vtp")
IMAGE_HINT = "give a NIfTI (.nii/.nii.gz), NRRD, MHA/MHD file or a DICOM series folder"


def _describe(path: Path) -> str:
    return f"'{path}'"


_MET_BYTES = {"MET_CHAR": 1, "MET_UCHAR": 1, "MET_SHORT": 2, "MET_USHORT": 2, "MET_INT": 4, "MET_UINT": 4,
              "MET_LONG": 4, "MET_ULONG": 4, "MET_LONG_LONG": 8, "MET_ULONG_LONG": 8, "MET_FLOAT": 4,
              "MET_DOUBLE": 8}


_NRRD_BYTES = {**dict.fromkeys(("signed char", "int8", "int8_t", "uchar", "unsigned char", "uint8", "uint8_t"), 1),
               **dict.fromkeys(("short", "short int", "signed short", "signed short int", "int16", "int16_t", "ushort",
                                "unsigned short", "unsigned short int", "uint16", "uint16_t"), 2),
               **dict.fromkeys(("int", "signed int", "int32", "int32_t", "uint", "unsigned int", "uint32", "uint32_t",
                                "float"), 4),
               **dict.fromkeys(("longlong", "long long", "long long int", "signed long long", "signed long long int",
                                "int64", "int64_t", "ulonglong", "unsigned long long", "unsigned long long int",
                                "uint64", "uint64_t", "double"), 8)}


def _inflated_size(handle, start: int) -> int:
    """Bytes of the gzip or zlib stream from ``start``; raises ValueError when it is cut short or damaged."""
    import zlib

    handle.seek(start)
    inflater = zlib.decompressobj(47)          # 32 + 15: a gzip or a zlib header
    total = 0
    try:
        for block in iter(lambda: handle.read(1 << 20), b""):
            total += len(inflater.decompress(block))
            while inflater.eof and inflater.unused_data:       # concatenated gzip members
                rest = inflater.unused_data
                inflater = zlib.decompressobj(47)
                total += len(inflater.decompress(rest))
        total += len(inflater.flush())
    except zlib.error as error:
        raise ValueError(f"its compressed data is damaged ({error})") from None
    if not inflater.eof:
        raise ValueError("its compressed data ends early (the file is truncated)")
    return total


def _expected_and_found(path: Path) -> tuple[int, int] | None:
    """(bytes of voxel data the header declares, bytes the file holds), or None for formats not checked."""
    name = path.name.lower()
    if name.endswith((".nrrd", ".nhdr")):
        import nrrd

        with open(path, "rb") as handle:
            try:
                header = nrrd.read_header(handle)
            except Exception as error:
                raise ValueError(f"its NRRD header cannot be read ({str(error).splitlines()[0][:160]})") from None
            data_start = handle.tell()
            itemsize = _NRRD_BYTES.get(str(header.get("type", "")).strip().lower())
            if itemsize is None:
                raise ValueError(f"its NRRD type {header.get('type')!r} is not a known scalar type")
            expected = int(np.prod(header["sizes"], dtype=np.int64)) * itemsize
            encoding = header.get("encoding", "raw")
            detached = header.get("data file") or header.get("datafile")
            if detached:
                data_path = (path.parent / str(detached)).resolve()
                if not data_path.exists():
                    raise ValueError(f"its data file '{data_path}' does not exist")
                with open(data_path, "rb") as data:
                    found = _inflated_size(data, 0) if encoding in ("gzip", "gz") else data_path.stat().st_size
            elif encoding in ("gzip", "gz"):
                found = _inflated_size(handle, data_start)
            elif encoding == "raw":
                found = path.stat().st_size - data_start
            else:
                return None
        return expected, found
    if name.endswith((".mha", ".mhd")):
        fields, data_start = {}, 0
        with open(path, "rb") as handle:
            for raw_line in iter(handle.readline, b""):
                key, _, value = raw_line.decode("latin-1").partition("=")
                fields[key.strip()] = value.strip()
                if key.strip() == "ElementDataFile":
                    data_start = handle.tell()
                    break
            try:
                sizes = [int(v) for v in fields["DimSize"].split()]
                itemsize = _MET_BYTES[fields["ElementType"]] * int(fields.get("ElementNumberOfChannels", "1"))
            except (KeyError, ValueError):
                raise ValueError("its MetaImage header lacks DimSize or a known ElementType") from None
            expected = int(np.prod(sizes, dtype=np.int64)) * itemsize
            compressed = fields.get("CompressedData", "False").lower() == "true"
            where = fields.get("ElementDataFile", "LOCAL")
            if where.upper() == "LOCAL":
                found = _inflated_size(handle, data_start) if compressed else path.stat().st_size - data_start
            else:
                data_path = path.parent / where
                if not data_path.exists():
                    raise ValueError(f"its data file '{data_path}' does not exist")
                with open(data_path, "rb") as data:
                    found = _inflated_size(data, 0) if compressed else data_path.stat().st_size
        return expected, found
    return None


def check_image_complete(path: str | os.PathLike, role: str = "image") -> None:
    """Refuse an image file whose voxel data is shorter than its header declares.

    SimpleITK fills a truncated compressed image with zeros without a word (vessels then read as
    free space) and crashes on a truncated uncompressed one, so NIfTI, NRRD and MetaImage files
    are checked before they are read: the decoded data must hold every voxel the header declares.
    """
    path = Path(path)
    if path.name.lower().endswith((".nii", ".nii.gz")):
        _check_nifti(path, role)
        return
    try:
        sizes = _expected_and_found(path)
    except ValueError as error:
        raise InputReadError(f"cannot read {role} {_describe(path)}: {error}; {IMAGE_HINT}") from None
    if sizes is not None and sizes[1] < sizes[0]:
        expected, found = sizes
        raise InputReadError(f"cannot read {role} {_describe(path)}: it is truncated (its header declares {expected:,} bytes of "
                             f"data, the file holds {found:,}); copy or export it again")


def _check_gzip_crc(path: Path) -> None:
    """Inflate a gzip file to its end, so that its CRC and length trailer are checked: nibabel stops
    at the last voxel and never reads them, so a flipped byte would give wrong voxels silently."""
    import gzip

    with gzip.open(path, "rb") as handle:
        while handle.read(1 << 22):
            pass


def _raw_nifti_header(path: Path):
    """The NIfTI header as written: nibabel's loader repairs zero voxel sizes to 1 and would hide them."""
    import gzip
    import io

    import nibabel as nib

    opener = gzip.open if path.name.lower().endswith(".gz") else open
    with opener(path, "rb") as handle:
        raw = handle.read(540)
    kind = nib.Nifti2Header if int.from_bytes(raw[:4], "little") == 540 or int.from_bytes(raw[:4], "big") == 540 \
        else nib.Nifti1Header
    return kind.from_fileobj(io.BytesIO(raw), check=False)


def _check_nifti_geometry(header, path: Path, role: str) -> None:
    """Refuse voxel sizes that are not positive finite numbers, and an image with no orientation
    (qform and sform codes both 0), which ITK would place by its voxel sizes alone: a NaN size is
    read as 1 mm, a zero one with a warning, a negative one mirrors the image."""
    sizes = np.asarray(header["pixdim"][1:4], float)
    if not np.all(np.isfinite(sizes)) or not np.all(sizes > 0):
        raise InvalidImageError(f"{role} {_describe(path)} has voxel sizes (pixdim) {', '.join(f'{v:g}' for v in sizes)}; "
                                "they must be positive numbers: fix the header or export the image again")
    qform, sform = int(header["qform_code"]), int(header["sform_code"])
    if qform == 0 and sform == 0:
        raise InvalidImageError(f"{role} {_describe(path)} has no orientation (its qform and sform codes are 0), so "
                                "it cannot be placed in patient space; export it again with its orientation")


def _check_nifti(path: Path, role: str) -> None:
    """A NIfTI file decoded once with nibabel: every voxel its header declares must be there, and a
    floating-point one must hold no NaN (SimpleITK reads NaN as 0 and zero-fills a truncated file,
    measured here)."""
    import nibabel as nib

    try:
        if path.name.lower().endswith(".gz"):
            _check_gzip_crc(path)
        image = nib.load(str(path))
        values = np.asanyarray(image.dataobj)
    except Exception as error:           # EOFError, OSError, zlib and header errors: all damage
        reason = str(error).strip().splitlines()[0][:200] if str(error).strip() else type(error).__name__
        raise InputReadError(f"cannot read {role} {_describe(path)}: it is truncated or damaged ({reason}); "
                             f"{IMAGE_HINT}") from None
    _check_nifti_geometry(_raw_nifti_header(path), path, role)
    if not np.issubdtype(values.dtype, np.floating):
        return
    bad = int(np.count_nonzero(~np.isfinite(values)))
    if bad:
        raise InvalidImageError(f"{role} {_describe(path)} contains {bad} NaN or infinite voxels; replace them "
                                "(for example with 0) before building a grid")


def _dicom_series_files(folder: Path, role: str, series: str | None) -> tuple[str, list[str]]:
    """The one series of a DICOM folder (``series``: its UID, when the folder holds several), and its
    files; refused when the folder holds several and none is named, or when slices are missing."""
    series_ids = list(sitk.ImageSeriesReader.GetGDCMSeriesIDs(str(folder)))
    if not series_ids:
        raise InputReadError(f"{role} folder {_describe(folder)} holds no DICOM series; {IMAGE_HINT}")
    if series is None and len(series_ids) > 1:
        listing = "; ".join(f"{uid} ({len(sitk.ImageSeriesReader.GetGDCMSeriesFileNames(str(folder), uid))} files"
                            f"{_series_description(folder, uid)})" for uid in series_ids)
        raise InputReadError(f"{role} folder {_describe(folder)} holds {len(series_ids)} DICOM series: {listing}; "
                             f"name one (series=, or --{role.lower()}-series on the command line)")
    if series is not None and series not in series_ids:
        raise InputReadError(f"{role} folder {_describe(folder)} has no series {series}; it has "
                             f"{', '.join(series_ids)}")
    uid = series or series_ids[0]
    files = list(sitk.ImageSeriesReader.GetGDCMSeriesFileNames(str(folder), uid))
    _check_slice_spacing(files, folder, role)
    return uid, files


def _series_description(folder: Path, uid: str) -> str:
    first = sitk.ImageSeriesReader.GetGDCMSeriesFileNames(str(folder), uid)[0]
    reader = sitk.ImageFileReader()
    reader.SetFileName(first)
    reader.ReadImageInformation()
    text = reader.GetMetaData("0008|103e").strip() if reader.HasMetaDataKey("0008|103e") else ""
    return f", '{text}'" if text else ""


def _check_slice_spacing(files: list[str], folder: Path, role: str) -> None:
    """Slices evenly spaced along the slice normal: a gap (missing slices) would stretch the volume."""
    if len(files) < 3:
        return
    positions = []
    normal = None
    for name in files:
        reader = sitk.ImageFileReader()
        reader.SetFileName(name)
        reader.ReadImageInformation()
        if not reader.HasMetaDataKey("0020|0032"):
            return
        positions.append([float(v) for v in reader.GetMetaData("0020|0032").split("\\")])
        if normal is None and reader.HasMetaDataKey("0020|0037"):
            cosines = [float(v) for v in reader.GetMetaData("0020|0037").split("\\")]
            normal = np.cross(cosines[:3], cosines[3:6])
    if normal is None:
        return
    depth = np.sort(np.asarray(positions) @ normal)
    gaps = np.diff(depth)
    if gaps.min() <= 0 or gaps.max() > 1.5 * np.median(gaps):
        missing = int(round(float(np.sum(gaps / np.median(gaps) - 1))))
        raise InputReadError(f"{role} folder {_describe(folder)}: its slices are not evenly spaced (gaps of "
                             f"{np.median(gaps):.3g} to {gaps.max():.3g} mm; about {max(missing, 1)} missing or "
                             "duplicated); export the whole series again")


def read_image(path: str | os.PathLike, role: str = "image", series: str | None = None) -> sitk.Image:
    """Read a 3D scalar image from any format SimpleITK reads, or from a DICOM series folder
    (``series``: the series UID, needed when the folder holds several).

    NIfTI, NRRD and MetaImage files are first checked to hold every voxel their header declares
    (:func:`check_image_complete`); a DICOM series to have no missing slices.
    """
    path = Path(path)
    if not path.exists():
        raise InputReadError(f"{role} {_describe(path)} does not exist; {IMAGE_HINT}")
    if path.is_file():
        check_image_complete(path, role)
    elif not path.is_dir():
        raise InputReadError(f"{role} {_describe(path)} is not a regular file or a folder; {IMAGE_HINT}")
    try:
        if path.is_dir():
            uid, files = _dicom_series_files(path, role, series)
            reader = sitk.ImageSeriesReader()
            reader.SetFileNames(files)
            image = reader.Execute()
            image.SetMetaData("CatheterRLPlanner_DICOMSeries", uid)
        else:
            image = sitk.ReadImage(str(path))
    except InputReadError:
        raise
    except RuntimeError as error:
        reason = str(error).strip().splitlines()[-1] if str(error).strip() else "unknown format"
        raise InputReadError(f"cannot read {role} {_describe(path)} ({reason}); {IMAGE_HINT}") from None
    return validate_image(image, role, str(path))


def validate_image(image: sitk.Image, role: str, source: str = "") -> sitk.Image:
    where = f" {_describe(Path(source))}" if source else ""
    if image.GetNumberOfComponentsPerPixel() != 1:
        raise InvalidImageError(f"{role}{where} has {image.GetNumberOfComponentsPerPixel()} components "
                                "per voxel; give a scalar (single-channel) image")
    if image.GetDimension() == 4 and image.GetSize()[3] == 1:
        image = image[:, :, :, 0]
    if image.GetDimension() != 3:
        raise InvalidImageError(f"{role}{where} is {image.GetDimension()}D; give a 3D volume")
    if min(image.GetSize()) < 1:
        raise InvalidImageError(f"{role}{where} has no voxels")
    values = sitk.GetArrayViewFromImage(image)
    if np.issubdtype(values.dtype, np.floating):
        bad = int(np.count_nonzero(~np.isfinite(values)))
        if bad:
            raise InvalidImageError(f"{role}{where} contains {bad} NaN or infinite voxels; "
                                    "replace them (for example with 0) before building a grid")
    return image


def read_segmentation_mask(path: str | os.PathLike, segment_names: Sequence[str] | None = None,
                           role: str = "segmentation") -> sitk.Image:
    """Union of the named segments (or of all segments) of a Slicer ``.seg.nrrd`` as a uint8 image."""
    import slicerio

    path = Path(path)
    if not path.exists():
        raise InputReadError(f"{role} {_describe(path)} does not exist")
    try:
        segmentation = slicerio.read_segmentation(str(path))
    except Exception as error:  # slicerio raises plain exceptions of several types
        raise InputReadError(f"cannot read {role} {_describe(path)} as a Slicer segmentation ({error})") from None
    segments = segmentation.get("segments", [])
    if not segments:
        raise EmptyMaskError(f"{role} {_describe(path)} has no segments")
    if segment_names:
        available = [s.get("name", s.get("id")) for s in segments]
        wanted = [s for s in segments if s.get("name") in segment_names or s.get("id") in segment_names]
        if not wanted:
            raise EmptyMaskError(f"{role} {_describe(path)} has no segment named {list(segment_names)}; "
                                 f"it has {available}")
        segments = wanted
    voxels = segmentation["voxels"]
    spatial_shape = voxels.shape[-3:]
    mask = np.zeros(spatial_shape, dtype=bool)
    for segment in segments:
        mask |= slicerio.segment_mask(segmentation, segment)
    geometry = ImageGeometry(shape=spatial_shape, ijk_to_ras=LPS_TO_RAS @ np.asarray(segmentation["ijkToLPS"]))
    return sitk_from_array(mask.astype(np.uint8), geometry)


def read_label_image(path: str | os.PathLike, role: str = "label map",
                     segment_names: Sequence[str] | None = None) -> sitk.Image:
    """A label map from an image file, a DICOM folder, or a Slicer ``.seg.nrrd``."""
    path = Path(path)
    if path.name.endswith(".seg.nrrd"):
        return read_segmentation_mask(path, segment_names, role)
    return read_image(path, role)


def read_streamlines(path: str | os.PathLike, coordinate_system: str | None = None,
                     role: str = "streamlines") -> list[np.ndarray]:
    """Streamlines in RAS mm from ``.trk``/``.tck`` (nibabel) or ``.vtk``/``.vtp`` polylines (vtk).

    VTK polylines written by Slicer are in LPS unless their header says ``SPACE=RAS``; pass
    ``coordinate_system`` to override what the file says.
    """
    path = Path(path)
    if not path.exists():
        raise InputReadError(f"{role} {_describe(path)} does not exist")
    suffix = path.suffix.lower()
    if suffix in (".trk", ".tck"):
        import nibabel as nib
        try:
            tractogram = nib.streamlines.load(str(path))
        except Exception as error:
            raise InputReadError(f"cannot read {role} {_describe(path)} as {suffix} tractography ({error})") from None
        # nibabel returns streamlines in RAS+ millimetres ("RASMM") for both formats.
        lines = [np.asarray(s, dtype=float) for s in tractogram.streamlines]
        # A .trk's header counts its streamlines (0: unknown); a file cut at a record boundary
        # loads without error but with fewer (nibabel's header then reports what it read).
        declared = _trk_declared_count(path) if suffix == ".trk" else None
        if declared and len(lines) != declared:
            raise InputReadError(f"{role} {_describe(path)} holds {len(lines)} streamlines but its header declares "
                                 f"{declared}: the file is truncated or damaged; copy or export it again")
    elif suffix in (".vtk", ".vtp"):
        lines = _read_vtk_polylines(path, coordinate_system, role)
    else:
        raise InputReadError(f"{role} {_describe(path)} has an unknown extension; "
                             f"give one of {', '.join(STREAMLINE_SUFFIXES)}")
    lines = [line for line in lines if len(line) > 0]
    if not lines:
        raise EmptyMaskError(f"{role} {_describe(path)} holds no streamline points")
    for line in lines:
        if not np.all(np.isfinite(line)):
            raise InvalidImageError(f"{role} {_describe(path)} has NaN or infinite coordinates")
    return lines


def _trk_declared_count(path: Path) -> int | None:
    """``n_count`` of a TrackVis header (bytes 988-991; ``hdr_size`` 1000 at 996 gives the byte order)."""
    import struct

    with open(path, "rb") as handle:
        header = handle.read(1000)
    if len(header) < 1000:
        return None
    for order in "<>":
        if struct.unpack_from(order + "i", header, 996)[0] == 1000:
            return struct.unpack_from(order + "i", header, 988)[0]
    return None


def _read_vtk_polylines(path: Path, coordinate_system: str | None, role: str) -> list[np.ndarray]:
    import vtk
    from vtk.util.numpy_support import vtk_to_numpy

    if path.suffix.lower() == ".vtk":
        reader = vtk.vtkPolyDataReader()
    else:
        reader = vtk.vtkXMLPolyDataReader()
    reader.SetFileName(str(path))
    reader.Update()
    polydata = reader.GetOutput()
    if polydata is None or polydata.GetNumberOfPoints() == 0:
        raise InputReadError(f"cannot read {role} {_describe(path)} as VTK polylines (no points)")
    if coordinate_system is None:
        header = reader.GetHeader() if hasattr(reader, "GetHeader") else ""
        coordinate_system = "RAS" if header and "SPACE=RAS" in header.upper() else "LPS"
    coordinate_system = coordinate_system.upper()
    if coordinate_system not in ("RAS", "LPS"):
        raise InputReadError(f"coordinate system must be RAS or LPS, got {coordinate_system!r}")
    points = vtk_to_numpy(polydata.GetPoints().GetData()).astype(float)
    if coordinate_system == "LPS":
        points = points * np.array([-1.0, -1.0, 1.0])
    lines_array = polydata.GetLines()
    lines: list[np.ndarray] = []
    if lines_array is not None and lines_array.GetNumberOfCells() > 0:
        offsets = vtk_to_numpy(lines_array.GetOffsetsArray())
        connectivity = vtk_to_numpy(lines_array.GetConnectivityArray())
        for start, stop in zip(offsets[:-1], offsets[1:]):
            lines.append(points[connectivity[start:stop]])
    return lines


@dataclass
class CstInput:
    """The corticospinal tracts either as a mask image or as streamlines to rasterise as tubes."""

    mask_image: sitk.Image | None = None
    streamlines_ras: list[np.ndarray] | None = None
    tube_radius_mm: float = 2.0
    source: str = ""

    def bounds_ras(self) -> tuple[np.ndarray, np.ndarray]:
        if self.mask_image is not None:
            return ImageGeometry.from_sitk(self.mask_image).bounds_ras()
        points = np.concatenate(self.streamlines_ras)
        return points.min(axis=0) - self.tube_radius_mm, points.max(axis=0) + self.tube_radius_mm


def read_cst(path: str | os.PathLike, tube_radius_mm: float = 2.0, coordinate_system: str | None = None,
             segment_names: Sequence[str] | None = None) -> CstInput:
    """Read the CST from a label map, a ``.seg.nrrd``, or tractography streamlines."""
    path = Path(path)
    if tube_radius_mm <= 0:
        raise InputReadError(f"the CST tube radius must be positive, got {tube_radius_mm} mm")
    name = path.name.lower()
    if name.endswith(STREAMLINE_SUFFIXES):
        lines = read_streamlines(path, coordinate_system, role="CST streamlines")
        return CstInput(streamlines_ras=lines, tube_radius_mm=tube_radius_mm, source=str(path))
    image = read_label_image(path, role="CST label map", segment_names=segment_names)
    if not np.any(sitk.GetArrayViewFromImage(image)):
        raise EmptyMaskError(f"the CST {_describe(path)} has no voxel: a grid built from it would have no CST; "
                             "check the file (or leave --cst out to plan without the tract)")
    return CstInput(mask_image=image, tube_radius_mm=tube_radius_mm, source=str(path))


def image_bounds_ras(image: sitk.Image) -> tuple[np.ndarray, np.ndarray]:
    return ImageGeometry.from_sitk(image).bounds_ras()


def boxes_overlap(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray]) -> bool:
    return bool(np.all(a[0] < b[1]) and np.all(b[0] < a[1]))


__all__ = ["CstInput", "array_from_sitk", "boxes_overlap", "image_bounds_ras", "read_cst", "read_image",
           "read_label_image", "read_segmentation_mask", "read_streamlines", "validate_image"]
