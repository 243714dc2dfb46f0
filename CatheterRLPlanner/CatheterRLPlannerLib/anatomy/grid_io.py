"""Saving and loading a grid: NRRD volumes Slicer opens in place and a ``grid.json`` with a manifest
(SHA-256, shape and size of every file) that loading verifies, so a damaged file or a folder that
mixes two grids is refused; the folder is written apart and swapped in whole.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from ..errors import InputReadError, PlannerInputError
from ..io_utils import atomic_folder, names_text, sha256_file, write_json_atomic
from .geometry import LPS_TO_RAS
from .grid import LABELS, OccupancyGrid


def _nrrd_header(grid: OccupancyGrid) -> dict:
    matrix = _as_3d_matrix(grid)
    ijk_to_lps = LPS_TO_RAS @ matrix
    return {"space": "left-posterior-superior", "space directions": ijk_to_lps[:3, :3].T,
            "space origin": ijk_to_lps[:3, 3], "kinds": ["domain"] * 3, "encoding": "gzip"}


def _as_3d_matrix(grid: OccupancyGrid) -> np.ndarray:
    """2D maps are saved as one-voxel-thick volumes so that Slicer shows them at the right place."""
    if grid.ndim == 3:
        return grid.index_to_ras
    slice_axis = grid.metadata.get("slice_axis", 1)
    normal = np.cross(grid.index_to_ras[:3, 0], grid.index_to_ras[:3, 1])
    normal = normal / np.linalg.norm(normal) * float(grid.metadata.get("slice_spacing_mm", 1.0))
    columns = [grid.index_to_ras[:3, 0], grid.index_to_ras[:3, 1]]
    columns.insert(slice_axis, normal)
    matrix = np.eye(4)
    matrix[:3, :3] = np.stack(columns, axis=1)
    matrix[:3, 3] = grid.index_to_ras[:3, 2]
    return matrix


def _as_3d_array(grid: OccupancyGrid, array: np.ndarray) -> np.ndarray:
    return array if grid.ndim == 3 else np.expand_dims(array, grid.metadata.get("slice_axis", 1))


def write_volume_nrrd(grid: OccupancyGrid, array: np.ndarray, path: str | os.PathLike) -> None:
    """A volume of the grid's shape as NRRD with the grid's LPS geometry (Slicer shows it in place),
    written atomically."""
    import nrrd

    from ..io_utils import atomic_path

    if np.shape(array) != grid.shape:
        raise PlannerInputError(f"a volume of shape {np.shape(array)} does not fit the grid {grid.shape}")
    with atomic_path(path) as tmp:
        nrrd.write(str(tmp), _as_3d_array(grid, np.asarray(array)), header=_nrrd_header(grid), index_order="F",
                   compression_level=NRRD_COMPRESSION_LEVEL)


def brain_surface_ras(grid: OccupancyGrid):
    """The brain's outer surface as a vtkPolyData in RAS (flying edges on the brain mask)."""
    import vtk
    from vtk.util import numpy_support

    if grid.ndim != 3 or "outside_brain" not in grid.masks:
        raise PlannerInputError("a brain surface needs a 3D grid with a brain mask")
    brain = (~grid.masks["outside_brain"]).astype(np.uint8)
    image = vtk.vtkImageData()
    image.SetDimensions(*grid.shape)
    # VTK images are x-fastest: the (i, j, k) array in Fortran order.
    image.GetPointData().SetScalars(numpy_support.numpy_to_vtk(brain.ravel(order="F"), deep=True))
    surface = vtk.vtkFlyingEdges3D()
    surface.SetInputData(image)
    surface.SetValue(0, 0.5)
    # A light smoothing (vertices stay within a fraction of a voxel) takes the voxel steps away.
    smooth = vtk.vtkWindowedSincPolyDataFilter()
    smooth.SetInputConnection(surface.GetOutputPort())
    smooth.SetNumberOfIterations(15)
    smooth.SetPassBand(0.1)
    smooth.NormalizeCoordinatesOn()
    smooth.Update()
    polydata = smooth.GetOutput()
    points = numpy_support.vtk_to_numpy(polydata.GetPoints().GetData()).astype(float)
    polydata.GetPoints().SetData(numpy_support.numpy_to_vtk(grid.index_to_ras_points(points), deep=True))
    return polydata


GRID_FILES = ("occupancy.nrrd", "clearance_mm.nrrd", "labels.nrrd")
NOGO_FILE = "nogo_clearance_mm.nrrd"      # written when the grid has margins
# gzip level of the grid's volumes: level 1 writes a 256^3 grid about 3.6 x faster than pynrrd's
# default 9, for files about 12 % larger (docs/benchmarks.md, "Saving a grid").
NRRD_COMPRESSION_LEVEL = 1
# The grid's files are written by this many threads, one file each (the machines have 2 cores).
NRRD_WRITE_THREADS = 2


def save_grid(grid: OccupancyGrid, out_dir: str | os.PathLike) -> dict:
    """Write occupancy.nrrd, clearance_mm.nrrd, labels.nrrd and grid.json, as one folder.

    The folder is written apart and swapped in whole (:func:`..io_utils.atomic_folder`): an
    interrupted or concurrent save leaves the previous grid or the new one, never a mix. grid.json
    holds a manifest of every file (SHA-256, shape, bytes) that :func:`load_grid` verifies.
    """
    import nrrd

    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise PlannerInputError(f"output '{out_dir}' exists and is not a folder")
    # The folder is replaced whole: never a folder that holds anything but a grid.
    if out_dir.is_dir() and any(out_dir.iterdir()):
        foreign = _non_grid_files(out_dir)
        if foreign:
            raise PlannerInputError(f"output '{out_dir}' holds files that are not a grid's ({names_text(foreign)}); "
                                    "choose a new or empty folder (a grid folder is replaced whole)")
    import contextlib
    import threading
    from concurrent.futures import ThreadPoolExecutor

    header = _nrrd_header(grid)
    # The arrays as they are (no copies): a 256^3 float map is 67 MB.
    volumes = {"occupancy.nrrd": lambda: grid.occupancy.view(np.uint8),
               "clearance_mm.nrrd": lambda: np.asarray(grid.clearance_mm, dtype=np.float32),
               "labels.nrrd": lambda: grid.labels}
    if grid.nogo_clearance_mm is not None:
        volumes[NOGO_FILE] = lambda: np.asarray(grid.nogo_clearance_mm, dtype=np.float32)
    summary = grid.summary()
    summary["files"] = sorted(volumes)

    # pynrrd copies a volume whole before compressing it: one float map at a time keeps that copy
    # to 67 MB on a 256^3 grid, while the byte maps are written beside it.
    one_float_map = threading.Lock()

    def write(tmp_dir: Path, name: str) -> dict:
        saved = _as_3d_array(grid, volumes[name]())
        with one_float_map if saved.itemsize > 1 else contextlib.nullcontext():
            nrrd.write(str(tmp_dir / name), saved, header=dict(header), index_order="F",
                       compression_level=NRRD_COMPRESSION_LEVEL)
        return {"sha256": sha256_file(tmp_dir / name), "shape": list(saved.shape),
                "bytes": (tmp_dir / name).stat().st_size}

    with atomic_folder(out_dir) as tmp_dir:
        # zlib releases the GIL: the files compress side by side (NRRD_WRITE_THREADS).
        with ThreadPoolExecutor(max_workers=NRRD_WRITE_THREADS) as pool:
            written = {name: pool.submit(write, tmp_dir, name) for name in volumes}
            manifest = {name: future.result() for name, future in written.items()}
        summary["manifest"] = manifest
        summary["checksum"] = _summary_checksum(summary)
        write_json_atomic(tmp_dir / "grid.json", summary)
    return summary


_REQUIRED_KEYS = ("ndim", "shape", "ijk_to_ras", "catheter_radius_mm")


def _non_grid_files(folder: Path) -> list[str]:
    """What in a folder is not part of a saved grid: files its grid.json does not list, and
    subfolders that are not grids themselves (the 2D map is one). Everything when it has no grid.json."""
    try:
        listed = set(json.loads((folder / "grid.json").read_text(encoding="utf-8")).get("files", [])) | {"grid.json"}
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, AttributeError):
        return sorted(path.name for path in folder.iterdir())
    foreign = []
    for path in sorted(folder.iterdir()):
        if path.is_dir() and not path.is_symlink():
            foreign += [f"{path.name}/{name}" for name in _non_grid_files(path)]
        elif path.name not in listed:
            foreign.append(path.name)
    return foreign


def _summary_checksum(summary: dict) -> str:
    """SHA-256 of grid.json's own content (without this checksum), in a canonical JSON form."""
    import hashlib

    content = {key: value for key, value in json.loads(json.dumps(summary)).items() if key != "checksum"}
    return hashlib.sha256(json.dumps(content, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _read_regular(name: str, dir_fd: int, grid_dir: Path) -> bytes:
    """A file of the folder, read relative to the folder's handle; refuses what is not a regular file
    (a FIFO would hang)."""
    import stat

    try:
        info = os.stat(name, dir_fd=dir_fd, follow_symlinks=True)
    except FileNotFoundError:
        raise InputReadError(f"grid folder '{grid_dir}' has no {name}; it is incomplete, build it again "
                             "with 'catheter-rl-planner grid'") from None
    if not stat.S_ISREG(info.st_mode):
        raise InputReadError(f"'{grid_dir / name}' is not a regular file")
    from ..io_utils import MAX_JSON_BYTES
    if name.endswith(".json") and info.st_size > MAX_JSON_BYTES:
        raise InputReadError(f"'{grid_dir / name}' is {info.st_size / 2 ** 20:.0f} MiB, not a grid's summary")
    fd = os.open(name, os.O_RDONLY, dir_fd=dir_fd)
    with os.fdopen(fd, "rb") as handle:
        return handle.read()


def _check_summary(summary, grid_dir: Path) -> None:
    if not isinstance(summary, dict):
        raise InputReadError(f"'{grid_dir / 'grid.json'}' is not a grid description (a JSON object)")
    missing = [key for key in _REQUIRED_KEYS if key not in summary]
    if missing:
        raise InputReadError(f"'{grid_dir / 'grid.json'}' lacks {', '.join(missing)}; build the grid again")
    if summary["ndim"] not in (2, 3):
        raise InputReadError(f"'{grid_dir / 'grid.json'}' says ndim {summary['ndim']!r}; a grid is 2D or 3D")
    try:
        matrix = np.asarray(summary["ijk_to_ras"], dtype=float)
        radius = float(summary["catheter_radius_mm"])
        shape = tuple(int(n) for n in summary["shape"])
    except (TypeError, ValueError):
        raise InputReadError(f"'{grid_dir / 'grid.json'}' has a malformed matrix, radius or shape") from None
    ndim = summary["ndim"]
    if matrix.shape != (4, ndim + 1) or not np.all(np.isfinite(matrix)):
        raise InputReadError(f"'{grid_dir / 'grid.json'}' has an ijk_to_ras that is not a finite {4}x{ndim + 1} "
                             "matrix")
    axes = matrix[:3, :ndim]
    if np.linalg.matrix_rank(axes, tol=1e-9) < ndim:
        raise InputReadError(f"'{grid_dir / 'grid.json'}' has a singular ijk_to_ras (voxel axes {axes.T.tolist()})")
    if not (np.isfinite(radius) and radius >= 0):
        raise InputReadError(f"'{grid_dir / 'grid.json'}' has a catheter radius of {radius} mm")
    if len(shape) != ndim or min(shape) < 1:
        raise InputReadError(f"'{grid_dir / 'grid.json'}' has shape {shape} for a {ndim}D grid")


def load_grid(grid_dir: str | os.PathLike) -> OccupancyGrid:
    """Load a grid written by :func:`save_grid`.

    Every file is read through one handle on the folder, so a save that swaps the folder meanwhile
    cannot mix two grids, and verified against grid.json's manifest (hash and shape); the three
    volumes must have the grid's shape. A folder that fails any check is refused with one line.
    """
    import hashlib
    import io

    import nrrd

    grid_dir = Path(grid_dir)
    if not (grid_dir / "grid.json").exists():
        raise InputReadError(f"'{grid_dir}' is not a grid folder (no grid.json); build one with "
                             "'catheter-rl-planner grid'")
    dir_fd = os.open(grid_dir, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        try:
            summary = json.loads(_read_regular("grid.json", dir_fd, grid_dir).decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as error:
            raise InputReadError(f"cannot read '{grid_dir / 'grid.json'}' ({error})") from None
        except RecursionError:
            raise InputReadError(f"cannot read '{grid_dir / 'grid.json'}' (nested too deeply)") from None
        _check_summary(summary, grid_dir)
        if "manifest" in summary and "checksum" not in summary:
            raise InputReadError(f"'{grid_dir / 'grid.json'}' has a manifest but no checksum; it was changed after "
                                 "it was saved, build the grid again")
        if "checksum" in summary and summary["checksum"] != _summary_checksum(summary):
            raise InputReadError(f"'{grid_dir / 'grid.json'}' was changed after it was saved (its checksum does not "
                                 "match); build the grid again")
        manifest = summary.get("manifest")
        volumes = {}
        optional = (NOGO_FILE,) if isinstance(manifest, dict) and NOGO_FILE in manifest else ()
        for name in GRID_FILES + optional:
            data = _read_regular(name, dir_fd, grid_dir)
            if manifest is not None:
                entry = manifest.get(name) if isinstance(manifest, dict) else None
                if not isinstance(entry, dict) or hashlib.sha256(data).hexdigest() != entry.get("sha256"):
                    raise InputReadError(f"grid folder '{grid_dir}': {name} is not the file its grid.json describes "
                                         "(a mix of two grids, or a damaged file); build the grid again")
            try:
                handle = io.BytesIO(data)
                header = nrrd.read_header(handle)
                volumes[name] = nrrd.read_data(header, handle, str(grid_dir / name), index_order="F")
            except Exception as error:       # pynrrd raises several types on damaged data
                raise InputReadError(f"cannot read '{grid_dir / name}' ({str(error).splitlines()[0][:200]})") from None
    finally:
        os.close(dir_fd)
    ndim = int(summary["ndim"])
    if ndim == 2:
        axis = summary.get("slice_axis", 1)
        try:
            volumes = {name: np.squeeze(array, axis=axis) for name, array in volumes.items()}
        except ValueError:
            raise InputReadError(f"grid folder '{grid_dir}': the volumes are not one-voxel-thick slices") from None
    shape = tuple(int(n) for n in summary["shape"])
    for name, array in volumes.items():
        if array.shape != shape:
            raise InputReadError(f"grid folder '{grid_dir}': {name} has shape {array.shape}, the grid {shape}; "
                                 "the folder mixes grids, build it again")
    for name in ("clearance_mm.nrrd",) + optional:
        values = volumes[name]
        if not np.all(np.isfinite(values) | np.isposinf(values)) or np.any(values < 0):
            raise InputReadError(f"grid folder '{grid_dir}': {name} holds NaN or negative values")
    occupancy, clearance, labels = (volumes[name] for name in GRID_FILES)
    nogo = volumes[NOGO_FILE].astype(np.float32) if optional else None
    masks = {name: labels == value for name, value in LABELS.items() if name != "free"}
    occupancy = occupancy.astype(bool)
    # The label map shows one structure per voxel; margin and entry are exact, others may be hidden
    # under a higher-priority structure (the counts in grid.json are the exact ones).
    metadata = {k: v for k, v in summary.items()
                if k not in ("ndim", "shape", "spacing_mm", "ijk_to_ras", "ijk_to_lps", "catheter_radius_mm",
                             "voxel_counts", "labels", "files", "manifest", "checksum")}
    return OccupancyGrid(occupancy=occupancy, clearance_mm=clearance.astype(np.float32), masks=masks,
                         index_to_ras=np.asarray(summary["ijk_to_ras"], dtype=float),
                         catheter_radius_mm=float(summary["catheter_radius_mm"]), metadata=metadata,
                         nogo_clearance_mm=nogo)
