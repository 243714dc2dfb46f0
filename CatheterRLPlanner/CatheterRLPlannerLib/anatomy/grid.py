"""The occupancy grid every planner shares, and how it is built from the anatomy.

Pipeline (:func:`build_grid`):

1. brain = T1 thresholded (native grid), largest component, holes filled;
2. vessels = ToF thresholded (native grid), small islands removed;
3. CST = a label map / ``.seg.nrrd`` or streamlines rasterised as tubes;
4. all masks carried onto one reference grid in physical space (1 mm, 256 mm cube centred on the
   brain's centroid by default);
5. the no-go anatomy a neurosurgeon avoids besides vessels and the CST: the ventricles and sulcal
   CSF segmented from the T1 (:func:`.segmentation.csf_from_t1`), the midline (a slab on the
   brain's mid-sagittal plane, :mod:`.midline`), and any structure the user names (``avoid``);
6. ``clearance_mm`` = the smallest, over the structures, of the Euclidean distance from each voxel
   centre to the structure's nearest voxel centre less the structure's safety margin
   (:func:`.structures.clearance_maps`; the brain boundary has none);
7. configuration space: a voxel is occupied when it is a raw obstacle or its clearance is under the
   catheter's radius, so a planner may treat the catheter as a point.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import SimpleITK as sitk

from ..errors import (EmptyMaskError, InObstacleError, InputReadError, NoOverlapError, OutsideGridError,
                      PlannerInputError)
from ..io_utils import atomic_folder, names_text, sha256_file, write_json_atomic
from .geometry import LPS_TO_RAS, ImageGeometry, array_from_sitk
from .rasterize import rasterize_tubes
from .readers import CstInput, boxes_overlap, image_bounds_ras, read_image, read_label_image
from .segmentation import (brain_mask_from_t1, brain_window, distance_in_window_mm, resample_mask,
                           vessel_mask_from_tof)
from .structures import (BOUNDARY, DEFAULT_MARGIN_MM, NOGO_STRUCTURES, RAW_STRUCTURES, AvoidSpec, check_margin,
                         clearance_maps, margins_for)

# Label values of labels.nrrd. A voxel belonging to several structures shows the first in this order.
LABELS = {"free": 0, "vessels": 1, "cst": 2, "outside_brain": 3, "margin": 4, "target": 5, "entry": 6,
          "ventricles": 7, "sulci": 8, "midline": 9, "avoid": 10}
LABEL_PRIORITY = ("vessels", "cst", "ventricles", "avoid", "midline", "sulci", "outside_brain", "margin", "target",
                  "entry")
# 2: grid.json holds a manifest of the files; 3: no-go anatomy and margins; 4: entries on the brain's
# closed hull (the files are those of 3; the version keys the cohort's grid cache).
GRID_FORMAT_VERSION = 4


# Peak memory of building a grid, per voxel of the cube: measured here with /usr/bin/time on patient
# 7's images (peak RSS 0.71 GB at 256^3, 1.25 GB at 341^3, 2.51 GB at 450^3 and 8.66 GB at 700^3
# voxels: 24 bytes a voxel above the imports), with a margin of 1.6 for other inputs.
BUILD_BYTES_PER_VOXEL = 40
BUILD_BASE_BYTES = 400 * 2**20


def estimated_grid_bytes(extent_mm: float, spacing_mm: float) -> float:
    """The memory (bytes) building a grid of this extent and spacing is expected to need at its peak."""
    voxels = float(np.ceil(extent_mm / spacing_mm)) ** 3
    return BUILD_BASE_BYTES + BUILD_BYTES_PER_VOXEL * voxels


def available_memory_bytes() -> float | None:
    """MemAvailable of /proc/meminfo (bytes), or None where unknown."""
    try:
        with open("/proc/meminfo") as handle:
            for line in handle:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024
    except OSError:
        pass
    return None


@dataclass
class GridConfig:
    """Settings of the anatomy-to-grid stage. Lengths are millimetres."""

    spacing_mm: float = 1.0
    extent_mm: float = 256.0
    catheter_diameter_mm: float = 2.5
    t1_threshold: float | None = None      # None: Otsu on the T1
    tof_threshold: float | None = None     # None: median + 6 robust sigmas of the ToF inside the brain
    min_vessel_island_mm3: float = 2.0
    cst_tube_radius_mm: float = 2.0
    # Keyhole entries sit on the convexity: entry voxels lie at or above this height (mm) relative to
    # the brain's centroid. None allows the whole outer surface.
    entry_min_height_mm: float | None = 0.0
    centre_ras: tuple[float, float, float] | None = None  # None: the brain's centroid
    # The no-go anatomy beyond vessels and the CST, each on by default.
    ventricles: bool = True
    sulci: bool = True
    midline: bool = True
    # Safety margin beyond the catheter radius (mm) for every no-go structure, and per structure.
    margin_mm: float = DEFAULT_MARGIN_MM
    margins_mm: dict = field(default_factory=dict)
    avoid: tuple = ()                      # AvoidSpec of the user's own no-go structures
    midline_plane: object = None           # a MidlinePlane; None: estimated from the brain's symmetry
    # (R, A, S, radius_mm): entries only within this sphere (a burr-hole site); None: the whole region.
    entry_zone: tuple | None = None

    @property
    def catheter_radius_mm(self) -> float:
        return 0.5 * self.catheter_diameter_mm

    def validate(self) -> None:
        """Refuse settings that cannot give a grid, and grids larger than this machine's free memory."""
        if not (np.isfinite(self.spacing_mm) and self.spacing_mm > 0):
            raise PlannerInputError(f"spacing must be positive, got {self.spacing_mm} mm")
        if not np.isfinite(self.extent_mm):
            raise PlannerInputError(f"extent must be a finite length, got {self.extent_mm} mm")
        if not self.extent_mm >= 4 * self.spacing_mm:
            raise PlannerInputError(f"extent {self.extent_mm} mm is too small for spacing {self.spacing_mm} mm")
        if not (np.isfinite(self.catheter_diameter_mm) and self.catheter_diameter_mm >= 0):
            raise PlannerInputError(f"catheter diameter must be >= 0, got {self.catheter_diameter_mm} mm")
        if not self.catheter_diameter_mm < self.extent_mm / 2:
            raise PlannerInputError(f"a catheter diameter of {self.catheter_diameter_mm} mm leaves no free space in a "
                                    f"{self.extent_mm} mm grid")
        if not (np.isfinite(self.cst_tube_radius_mm) and 0 < self.cst_tube_radius_mm <= self.extent_mm / 4):
            raise PlannerInputError(f"the CST tube radius must be in (0, {self.extent_mm / 4:g}] mm, got "
                                    f"{self.cst_tube_radius_mm} mm")
        if not (np.isfinite(self.min_vessel_island_mm3) and self.min_vessel_island_mm3 >= 0):
            raise PlannerInputError(f"the smallest vessel island must be >= 0 mm^3, got {self.min_vessel_island_mm3}")
        required = estimated_grid_bytes(self.extent_mm, self.spacing_mm)
        available = available_memory_bytes()
        if available is not None and required > available:
            raise PlannerInputError(f"a {self.extent_mm:g} mm grid at {self.spacing_mm:g} mm needs about "
                                    f"{required / 2**30:.1f} GiB of memory; this machine has {available / 2**30:.1f} "
                                    "GiB free. Use a larger spacing or a smaller extent")
        for name in ("t1_threshold", "tof_threshold"):
            value = getattr(self, name)
            if value is not None and not np.isfinite(value):
                raise PlannerInputError(f"{name} must be a finite number, got {value}")
        check_margin(self.margin_mm)
        for name, value in self.margins_mm.items():
            if name not in NOGO_STRUCTURES:
                raise PlannerInputError(f"no structure '{name}' takes a margin; the structures are "
                                        f"{', '.join(NOGO_STRUCTURES)}")
            check_margin(value, f"margin for {name}")
        for spec in self.avoid:
            if not isinstance(spec, AvoidSpec):
                raise PlannerInputError(f"avoid holds AvoidSpec values, got {spec!r}")
        if self.entry_zone is not None:
            zone = tuple(self.entry_zone)
            if (len(zone) != 4 or not all(isinstance(v, (int, float)) and np.isfinite(v) for v in zone)
                    or not zone[3] > 0):
                raise PlannerInputError(f"the entry zone is R,A,S,RADIUS_MM with a positive radius, got {zone}")
        if len({spec.margin_mm for spec in self.avoid}) > 1:
            raise PlannerInputError("the --avoid structures are one class: give them one margin (or none)")


# --------------------------------------------------------------------------------------------
# Target region specifications
# --------------------------------------------------------------------------------------------
@dataclass
class TargetSpec:
    """A target region: a label volume, a sphere around a fiducial, or a named sample structure."""

    label_path: str | None = None
    label_value: int | None = None          # None: any non-zero label
    centre_ras: tuple[float, float, float] | None = None
    radius_mm: float = 5.0
    name: str | None = None

    def describe(self) -> str:
        if self.label_path:
            return f"label volume {self.label_path}" + (f" (label {self.label_value})" if self.label_value else "")
        if self.centre_ras is not None:
            return f"sphere r={self.radius_mm} mm at RAS {tuple(round(c, 2) for c in self.centre_ras)}"
        return f"structure '{self.name}'"


def _point_text(point, decimals: int = 2) -> str:
    return "(" + ", ".join(f"{float(v):.{decimals}f}" for v in np.asarray(point, dtype=float).ravel()) + ")"


_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"


def parse_target(text: str, structures_file: str | os.PathLike | None = None) -> TargetSpec:
    """Parse the CLI's ``--target``: ``FILE[:LABEL]``, ``R,A,S[,RADIUS]`` or a structure name."""
    text = text.strip()
    if re.fullmatch(rf"{_NUMBER}(,{_NUMBER}){{2,3}}", text):
        values = [float(v) for v in text.split(",")]
        radius = values[3] if len(values) == 4 else 5.0
        if not all(np.isfinite(values)):
            raise PlannerInputError(f"target '{text}' must be finite numbers")
        if not 0 < radius <= 500:
            raise PlannerInputError(f"target radius must be in (0, 500] mm, got {radius} mm")
        return TargetSpec(centre_ras=tuple(values[:3]), radius_mm=radius)
    path_text, _, label_text = text.partition(":") if re.search(r":\d+$", text) else (text, "", "")
    if Path(path_text).exists():
        return TargetSpec(label_path=path_text, label_value=int(label_text) if label_text else None)
    structures = load_structures(structures_file) if structures_file else {}
    if text in structures:
        return TargetSpec(name=text)
    hint = (f"; known structures: {', '.join(sorted(structures))}" if structures else
            "; named structures come from a structures.json beside the T1, or from a cohort patient "
            "(--patient N; 'catheter-rl-planner info --patient N' lists them)")
    raise PlannerInputError(f"target '{text}' is neither a file, 'R,A,S[,radius]' nor a known structure{hint}")


def load_structures(structures_file: str | os.PathLike) -> dict:
    path = Path(structures_file)
    if not path.exists():
        return {}
    try:
        return json.loads(path.read_text())["structures"]
    except (json.JSONDecodeError, KeyError) as error:
        raise InputReadError(f"cannot read structures file '{path}' ({error})") from None


def target_mask_on(reference: ImageGeometry, spec: TargetSpec, structures_file: str | os.PathLike | None
                   ) -> np.ndarray:
    if spec.name is not None:
        structures = load_structures(structures_file) if structures_file else {}
        if spec.name not in structures:
            raise PlannerInputError(f"unknown target structure '{spec.name}'")
        entry = structures[spec.name]
        label_path = Path(structures_file).parent / entry["label_file"]
        spec = TargetSpec(label_path=str(label_path), label_value=int(entry["label_value"]))
    if spec.label_path is not None:
        image = read_label_image(spec.label_path, role="target label volume")
        values = array_from_sitk(image)
        mask = values == spec.label_value if spec.label_value is not None else values != 0
        if not mask.any():
            raise EmptyMaskError(f"target {spec.describe()} has no voxel with that label")
        source = ImageGeometry.from_sitk(image)
        if not boxes_overlap(source.bounds_ras(), reference.bounds_ras()):
            raise NoOverlapError(f"target {spec.describe()} lies outside the grid")
        return resample_mask(mask, source, reference, mode="majority") | _nearest_voxel_of(mask, source, reference)
    centre = np.asarray(spec.centre_ras, dtype=float)
    centre_ijk = reference.ras_to_ijk_points(centre)
    if not reference.contains_ijk(centre_ijk)[0]:
        raise OutsideGridError(f"target centre RAS {_point_text(centre)} lies outside the grid "
                               f"(RAS bounds {_point_text(reference.bounds_ras()[0], 1)} to "
                               f"{_point_text(reference.bounds_ras()[1], 1)})")
    return sphere_mask(reference, centre, spec.radius_mm)


def _nearest_voxel_of(mask: np.ndarray, source: ImageGeometry, reference: ImageGeometry) -> np.ndarray:
    """A target smaller than a reference voxel still marks the voxel holding its centroid."""
    out = np.zeros(reference.shape, dtype=bool)
    centroid = source.ijk_to_ras_points(np.argwhere(mask).mean(axis=0))
    ijk = np.round(reference.ras_to_ijk_points(centroid)).astype(int)
    if np.all((ijk >= 0) & (ijk < reference.shape)):
        out[tuple(ijk)] = True
    return out


def sphere_mask(geometry: ImageGeometry, centre_ras: np.ndarray, radius_mm: float) -> np.ndarray:
    """Voxels whose centre lies within ``radius_mm`` of a point; at least the voxel holding it."""
    mask = rasterize_tubes([np.asarray(centre_ras, dtype=float)[None, :]], [np.array([radius_mm])], geometry)
    ijk = np.round(geometry.ras_to_ijk_points(centre_ras)).astype(int)
    if np.all((ijk >= 0) & (ijk < geometry.shape)):
        mask[tuple(ijk)] = True
    return mask


# --------------------------------------------------------------------------------------------
# The grid
# --------------------------------------------------------------------------------------------
@dataclass(eq=False)
class OccupancyGrid:
    """A 2D or 3D occupancy grid in configuration space, with its geometry and clearance map.

    ``occupancy`` is True where the catheter's centre may not go (raw obstacle or within the
    catheter radius of one). ``masks`` holds one boolean array per structure (``vessels``, ``cst``,
    ``outside_brain``, ``margin``, ``target``, ``entry``). ``index_to_ras`` maps homogeneous grid
    indices to RAS: 4x4 for 3D grids, 4x3 for a 2D slice (its two in-plane voxel axes plus origin).
    """

    occupancy: np.ndarray
    clearance_mm: np.ndarray
    masks: dict[str, np.ndarray]
    index_to_ras: np.ndarray
    catheter_radius_mm: float
    metadata: dict = field(default_factory=dict)
    # The clearance to the no-go structures alone (beyond their margins; the brain boundary left
    # out): what a planner raises to keep more than the margin (None: not known, use clearance_mm).
    nogo_clearance_mm: np.ndarray | None = None

    def __post_init__(self) -> None:
        # The compiled kernels index every array with the occupancy's strides: a clearance map or a
        # mask of another shape would be read out of bounds.
        shape = np.shape(self.occupancy)
        if len(shape) not in (2, 3):
            raise PlannerInputError(f"a grid is 2D or 3D, got an occupancy of shape {shape}")
        if np.shape(self.clearance_mm) != shape:
            raise PlannerInputError(f"the clearance map has shape {np.shape(self.clearance_mm)}, the occupancy {shape}")
        if self.nogo_clearance_mm is not None and np.shape(self.nogo_clearance_mm) != shape:
            raise PlannerInputError(f"the no-go clearance map has shape {np.shape(self.nogo_clearance_mm)}, the "
                                    f"occupancy {shape}")
        for name, mask in self.masks.items():
            if np.shape(mask) != shape:
                raise PlannerInputError(f"the {name} mask has shape {np.shape(mask)}, the occupancy {shape}")
        if np.shape(self.index_to_ras) != (4, len(shape) + 1):
            raise PlannerInputError(f"index_to_ras must be 4 x {len(shape) + 1} for a {len(shape)}D grid, got "
                                    f"{np.shape(self.index_to_ras)}")

    # --- geometry -------------------------------------------------------------------------
    @property
    def ndim(self) -> int:
        return self.occupancy.ndim

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(self.occupancy.shape)

    @property
    def spacing_mm(self) -> np.ndarray:
        return np.linalg.norm(self.index_to_ras[:3, :self.ndim], axis=0)

    @property
    def ijk_to_ras(self) -> np.ndarray:
        return self.index_to_ras

    @property
    def ijk_to_lps(self) -> np.ndarray:
        return LPS_TO_RAS @ self.index_to_ras

    def index_to_ras_points(self, index: np.ndarray) -> np.ndarray:
        index = np.asarray(index, dtype=float)
        return index @ self.index_to_ras[:3, :self.ndim].T + self.index_to_ras[:3, self.ndim]

    def ras_to_index_points(self, ras: np.ndarray) -> np.ndarray:
        """Continuous grid indices of RAS points; for a 2D slice, of their projection onto the plane."""
        ras = np.asarray(ras, dtype=float)
        return (ras - self.index_to_ras[:3, self.ndim]) @ self._ras_to_index_axes()

    def _ras_to_index_axes(self) -> np.ndarray:
        """The pseudo-inverse of the index axes (transposed), kept until ``index_to_ras`` changes:
        planners convert points thousands of times per plan, and the inverse is most of the cost."""
        key = (self.index_to_ras.shape, self.index_to_ras.tobytes())
        cached = self.__dict__.get("_ras_to_index_cache")
        if cached is None or cached[0] != key:
            cached = (key, np.linalg.pinv(self.index_to_ras[:3, :self.ndim]).T)
            self.__dict__["_ras_to_index_cache"] = cached
        return cached[1]

    def distance_from_plane_mm(self, ras: np.ndarray) -> np.ndarray:
        """How far RAS points lie from the grid (0 for 3D grids; out-of-plane distance for 2D)."""
        projected = self.index_to_ras_points(self.ras_to_index_points(ras))
        return np.linalg.norm(np.asarray(ras, dtype=float) - projected, axis=-1)

    def contains_index(self, index: np.ndarray) -> np.ndarray:
        index = np.atleast_2d(index)
        return np.all((index >= -0.5) & (index < np.asarray(self.shape) - 0.5), axis=-1)

    def ras_to_cell(self, ras: np.ndarray, role: str = "point", require_free: bool = True) -> tuple[int, ...]:
        """The grid cell holding an RAS point, checked to be inside the grid (and free)."""
        ras = np.asarray(ras, dtype=float).reshape(3)
        if not np.all(np.isfinite(ras)):
            raise PlannerInputError(f"{role} RAS {_point_text(ras)} is not a finite point")
        index = self.ras_to_index_points(ras)
        lo, hi = self.bounds_ras()
        if not self.contains_index(index)[0]:
            raise OutsideGridError(f"{role} RAS {_point_text(ras)} lies outside the grid "
                                   f"(RAS bounds {_point_text(lo, 1)} to {_point_text(hi, 1)})")
        if self.ndim == 2:
            off_plane = float(self.distance_from_plane_mm(ras))
            if off_plane > 0.5 * float(self.metadata.get("slice_spacing_mm", self.spacing_mm.max())) + 1e-6:
                raise OutsideGridError(f"{role} RAS {_point_text(ras)} is {off_plane:.1f} mm off the "
                                       "2D map's plane; give a point on the slice")
        cell = tuple(int(v) for v in np.round(index))
        if require_free and self.occupancy[cell]:
            structure = self.structure_at(cell)
            raise InObstacleError(f"{role} RAS {_point_text(ras)} lies in an obstacle ({structure}, "
                                  f"clearance {self.clearance_mm[cell]:.2f} mm < catheter radius "
                                  f"{self.catheter_radius_mm:.2f} mm); move it into free space")
        return cell

    def structure_at(self, cell: tuple[int, ...]) -> str:
        for name in LABEL_PRIORITY:
            mask = self.masks.get(name)
            if mask is not None and mask[cell]:
                return name
        return "free"

    def bounds_ras(self) -> tuple[np.ndarray, np.ndarray]:
        corners = np.array(np.meshgrid(*[(-0.5, n - 0.5) for n in self.shape], indexing="ij")).reshape(self.ndim, -1).T
        points = self.index_to_ras_points(corners)
        return points.min(axis=0), points.max(axis=0)

    # --- derived volumes -------------------------------------------------------------------
    @property
    def free(self) -> np.ndarray:
        return ~self.occupancy

    @property
    def labels(self) -> np.ndarray:
        """uint8 label map (see :data:`LABELS`); overlapping structures show the higher priority."""
        labels = np.zeros(self.shape, dtype=np.uint8)
        for name in reversed(LABEL_PRIORITY):
            mask = self.masks.get(name)
            if mask is not None:
                labels[mask] = LABELS[name]
        return labels

    def voxel_counts(self) -> dict[str, int]:
        counts = {name: int(np.count_nonzero(mask)) for name, mask in self.masks.items()}
        counts["occupied"] = int(np.count_nonzero(self.occupancy))
        counts["free"] = int(self.occupancy.size - counts["occupied"])
        return counts

    def summary(self) -> dict:
        return {
            "format_version": GRID_FORMAT_VERSION,
            "ndim": self.ndim,
            "shape": list(self.shape),
            "spacing_mm": [float(s) for s in self.spacing_mm],
            "ijk_to_ras": np.asarray(self.index_to_ras).tolist(),
            "ijk_to_lps": np.asarray(self.ijk_to_lps).tolist(),
            "catheter_radius_mm": float(self.catheter_radius_mm),
            "voxel_counts": self.voxel_counts(),
            "labels": LABELS,
            **{k: v for k, v in self.metadata.items() if k not in ("format_version",)},
        }

    # --- 2D maps ---------------------------------------------------------------------------
    def coarsened(self, factor: int) -> "OccupancyGrid":
        """A view of this grid with ``factor``-times larger voxels, conservative: a view voxel is
        occupied (or in a structure) when any of its voxels is, and its clearance is their smallest.

        View voxel v covers voxels ``factor * v`` .. ``factor * v + factor - 1`` on each axis (the
        grid is padded with occupied voxels to a multiple of ``factor``); its centre is voxel
        ``factor * v + (factor - 1) / 2``.
        """
        factor = int(factor)
        if factor < 1:
            raise PlannerInputError(f"a coarsening factor must be >= 1, got {factor}")
        if factor == 1:
            return self
        shape = np.asarray(self.shape)
        padded = -(-shape // factor) * factor
        widths = [(0, int(p - n)) for p, n in zip(padded, shape)]
        blocks = tuple(int(v) for pair in zip(padded // factor, [factor] * self.ndim) for v in pair)
        axes = tuple(range(1, 2 * self.ndim, 2))

        def reduce(array, fill, how):
            return how(np.pad(array, widths, constant_values=fill).reshape(blocks), axis=axes)

        occupancy = reduce(self.occupancy, True, np.any)
        clearance = reduce(self.clearance_mm.astype(np.float32), 0.0, np.min)
        nogo = None if self.nogo_clearance_mm is None else reduce(self.nogo_clearance_mm.astype(np.float32), 0.0,
                                                                   np.min)
        masks = {name: reduce(mask, False, np.any) for name, mask in self.masks.items()}
        matrix = np.array(self.index_to_ras, dtype=float)
        axes_matrix = matrix[:3, :self.ndim]
        matrix[:3, self.ndim] = matrix[:3, self.ndim] + axes_matrix @ np.full(self.ndim, (factor - 1) / 2.0)
        matrix[:3, :self.ndim] = axes_matrix * factor
        metadata = {**self.metadata, "coarsened_from_spacing_mm": [float(v) for v in self.spacing_mm],
                    "coarsening_factor": factor}
        return OccupancyGrid(occupancy=occupancy, clearance_mm=clearance, masks=masks, index_to_ras=matrix,
                             catheter_radius_mm=self.catheter_radius_mm, metadata=metadata, nogo_clearance_mm=nogo)

    def with_catheter_radius(self, radius_mm: float) -> "OccupancyGrid":
        """This grid's configuration space for another catheter radius (the same anatomy).

        The clearance map does not depend on the catheter, so only the margin, the free space and
        the entry shell are redone. The target region keeps its free cells; cells that were margin
        for a thicker catheter do not rejoin it (the grid holds the target only as free cells).
        Raises :class:`EmptyMaskError` when the radius leaves no free voxel.
        """
        radius_mm = float(radius_mm)
        if not (np.isfinite(radius_mm) and radius_mm >= 0):
            raise PlannerInputError(f"a catheter radius must be >= 0, got {radius_mm} mm")
        if abs(radius_mm - self.catheter_radius_mm) <= 1e-9:
            return self
        if self.metadata.get("coarsening_factor"):
            raise PlannerInputError("a coarsened view has no exact clearance map to re-margin; re-margin the full grid")
        obstacle = self.raw_obstacle()
        occupancy = obstacle | (self.clearance_mm < radius_mm)
        free = ~occupancy
        if not free.any():
            raise _no_free_voxel(radius_mm)
        masks = dict(self.masks)
        masks["margin"] = occupancy & ~obstacle
        brain = ~self.masks["outside_brain"] if "outside_brain" in self.masks else np.ones(self.shape, dtype=bool)
        centre = self.metadata.get("brain_centroid_ras")
        masks["entry"] = _entry_mask(brain, free, self.spacing_mm, self.index_to_ras, radius_mm,
                                     self.metadata.get("entry_min_height_mm", 0.0),
                                     np.asarray(centre) if centre is not None else None, rules=self.metadata)
        masks["target"] = self.masks["target"] & free if "target" in self.masks else np.zeros(self.shape, bool)
        metadata = {**self.metadata, "remargined_from_radius_mm": float(self.catheter_radius_mm)}
        return OccupancyGrid(occupancy=occupancy, clearance_mm=self.clearance_mm, masks=masks,
                             index_to_ras=self.index_to_ras, catheter_radius_mm=radius_mm, metadata=metadata,
                             nogo_clearance_mm=self.nogo_clearance_mm)

    def raw_obstacle(self) -> np.ndarray:
        """The voxels inside any structure (before margins)."""
        obstacle = np.zeros(self.shape, dtype=bool)
        for name in RAW_STRUCTURES:
            if name in self.masks:
                obstacle |= self.masks[name]
        return obstacle

    def nogo_clearance(self) -> np.ndarray:
        """The clearance to the no-go structures beyond their margins, the brain boundary left out
        (computed from the masks when the grid does not hold it)."""
        if self.nogo_clearance_mm is None:
            if self.metadata.get("coarsening_factor"):
                return self.clearance_mm
            raw = {name: self.masks[name] for name in RAW_STRUCTURES if name in self.masks}
            margins = {name: float(self.margins_mm.get(name, 0.0)) for name in raw}
            self.nogo_clearance_mm = clearance_maps(raw, margins, self.spacing_mm)[1] if raw else \
                np.full(self.shape, np.inf, np.float32)
        return self.nogo_clearance_mm

    @property
    def margins_mm(self) -> dict[str, float]:
        """Each structure's safety margin beyond the catheter radius (mm), as the grid was built."""
        return {name: float(value) for name, value in self.metadata.get("margins_mm", {}).items()}

    def slice2d(self, axis: str | int = "coronal", index: int | None = None) -> "OccupancyGrid":
        """A 2D map: one slice of this 3D grid, with its in-plane geometry kept.

        ``axis`` is a grid axis (0, 1, 2) or the anatomical plane of an RAS-aligned grid
        (``sagittal`` = constant i, ``coronal`` = constant j, ``axial`` = constant k). The default is
        the central coronal slice, as in the paper. Clearance and margin are recomputed within the
        plane, because a 2D planner cannot see obstacles above or below it.
        """
        if self.ndim != 3:
            raise PlannerInputError("slice2d needs a 3D grid")
        planes = {"sagittal": 0, "coronal": 1, "axial": 2}
        axis_index = planes[axis] if isinstance(axis, str) else int(axis)
        if isinstance(axis, str):
            # Pick the grid axis most aligned with the plane's normal (R, A or S).
            axis_index = int(np.argmax(np.abs(self.index_to_ras[planes[axis], :3]) / self.spacing_mm))
        if index is None:
            index = self.shape[axis_index] // 2
        if not 0 <= index < self.shape[axis_index]:
            raise OutsideGridError(f"slice index {index} outside 0..{self.shape[axis_index] - 1}")
        take = [slice(None)] * 3
        take[axis_index] = index
        take = tuple(take)
        in_plane = [a for a in range(3) if a != axis_index]
        index_to_ras = np.zeros((4, 3))
        index_to_ras[:, 0] = self.index_to_ras[:, in_plane[0]]
        index_to_ras[:, 1] = self.index_to_ras[:, in_plane[1]]
        index_to_ras[:, 2] = self.index_to_ras[:, 3] + index * self.index_to_ras[:, axis_index]
        raw = {name: self.masks[name][take] for name in RAW_STRUCTURES if name in self.masks}
        target = self.masks["target"][take] if "target" in self.masks else None
        metadata = {k: v for k, v in self.metadata.items() if k not in ("entry_rule",)}
        metadata.update({"slice_axis": axis_index, "slice_index": int(index),
                         "slice_spacing_mm": float(self.spacing_mm[axis_index]),
                         "parent_shape": list(self.shape)})
        entry_min_height = self.metadata.get("entry_min_height_mm", 0.0)
        centre = self.metadata.get("brain_centroid_ras")
        return assemble_grid(raw, target, index_to_ras, self.catheter_radius_mm, metadata,
                             entry_min_height_mm=entry_min_height,
                             centroid_ras=np.asarray(centre) if centre is not None else None,
                             margins_mm=self.margins_mm)


def _entry_mask(brain: np.ndarray, free: np.ndarray, spacing: np.ndarray, index_to_ras: np.ndarray,
                catheter_radius_mm: float, min_height_mm: float | None, centroid_ras: np.ndarray | None,
                rules: dict | None = None) -> np.ndarray:
    """Free voxels in the outermost free shell under the brain's outer surface (the skull side).
    ``rules`` (the grid's metadata) may restrict them to a hemisphere (``entry_hemisphere``) and to
    a sphere (``entry_zone``)."""
    depth_mm = distance_in_window_mm(~brain, spacing, brain_window(~brain), 0.0)
    return _entry_rules(_entry_shell(free, depth_mm, spacing, catheter_radius_mm), brain, spacing, index_to_ras,
                        catheter_radius_mm, min_height_mm, centroid_ras, rules)


def _entry_shell(free: np.ndarray, depth_mm: np.ndarray, spacing: np.ndarray, catheter_radius_mm: float) -> np.ndarray:
    """The free voxels within one voxel of the catheter's radius below the brain's surface."""
    return free & (depth_mm <= _shell_reach_mm(spacing, catheter_radius_mm))


def _shell_reach_mm(spacing: np.ndarray, catheter_radius_mm: float) -> float:
    return catheter_radius_mm + float(np.max(spacing)) + 1e-6


def _entry_rules(shell: np.ndarray, brain: np.ndarray, spacing: np.ndarray, index_to_ras: np.ndarray,
                 catheter_radius_mm: float, min_height_mm: float | None, centroid_ras: np.ndarray | None,
                 rules: dict | None) -> np.ndarray:
    """The entry shell (:func:`_entry_shell`) cut to the convexity and to the height, hemisphere
    and zone rules of ``rules`` (the grid's metadata)."""
    rules = rules or {}
    hemisphere = rules.get("entry_hemisphere")
    reach = _shell_reach_mm(spacing, catheter_radius_mm)
    if shell.any() and brain.ndim == 3:
        # On the convexity: at the closed hull's surface, not at the mouth of a fissure or cistern.
        from .regions import convexity_depth_mm
        hull_depth, tolerance = convexity_depth_mm(brain, spacing)
        shell &= hull_depth <= reach + 2.0 * tolerance
    if not shell.any():
        return shell
    # The height, hemisphere and zone rules, on the shell's cells (their RAS computed once).
    cells = np.argwhere(shell)
    ndim = brain.ndim
    ras = cells @ index_to_ras[:3, :ndim].T + index_to_ras[:3, ndim]
    keep = np.ones(len(cells), dtype=bool)
    if min_height_mm is not None and centroid_ras is not None:
        keep &= ras[:, 2] >= centroid_ras[2] + min_height_mm
    if hemisphere is not None:
        # Entries on the target's side of the midline only (a path may not cross it).
        side = ras @ np.asarray(hemisphere["normal_ras"], float) - float(hemisphere["offset_mm"])
        keep &= side * float(hemisphere["sign"]) > 0
    zone = rules.get("entry_zone")
    if zone:
        keep &= np.linalg.norm(ras - np.asarray(zone["centre_ras"], float), axis=1) <= float(zone["radius_mm"])
    shell[tuple(cells[~keep].T)] = False
    return shell


def _no_free_voxel(catheter_radius_mm: float) -> EmptyMaskError:
    return EmptyMaskError(f"a catheter of {2 * catheter_radius_mm:g} mm diameter leaves no free voxel: every voxel is "
                          "within its radius of an obstacle; use a thinner catheter or a finer grid")


def assemble_grid(raw: dict[str, np.ndarray], target: np.ndarray | None, index_to_ras: np.ndarray,
                  catheter_radius_mm: float, metadata: dict, entry_min_height_mm: float | None = 0.0,
                  centroid_ras: np.ndarray | None = None, margins_mm: dict[str, float] | None = None) -> OccupancyGrid:
    """Clearance, configuration space, entry and target regions from raw structure masks.

    ``margins_mm`` gives each structure's safety margin beyond the catheter radius (none: 0); the
    clearance map is the distance to the structures less their margins (:func:`.structures.clearance_maps`).
    """
    unknown = sorted(set(raw) - set(RAW_STRUCTURES))
    if unknown:
        raise PlannerInputError(f"unknown structures {unknown}; the structures are {', '.join(RAW_STRUCTURES)}")
    shape = next(iter(raw.values())).shape
    ndim = len(shape)
    spacing = np.linalg.norm(index_to_ras[:3, :ndim], axis=0)
    obstacle = np.zeros(shape, dtype=bool)
    for mask in raw.values():
        obstacle |= mask
    if obstacle.all():
        raise EmptyMaskError("every voxel of the grid is an obstacle; check the thresholds and inputs")
    # The boundary never has a margin: the catheter enters through it.
    margins = {name: 0.0 if name == BOUNDARY else float((margins_mm or {}).get(name, 0.0)) for name in raw}
    depth = None
    if any(margins[name] for name in raw):
        clearance, nogo, depth = clearance_maps(raw, margins, spacing)
        depth = depth if BOUNDARY in raw else None
    else:   # no margins: one distance transform of every obstacle; the no-go map when asked for
        window = brain_window(raw[BOUNDARY]) if BOUNDARY in raw else None
        clearance = distance_in_window_mm(obstacle, spacing, window, 0.0)
        nogo = None
    metadata = {**metadata, "margins_mm": {name: margins[name] for name in raw}}
    occupancy = obstacle | (clearance < catheter_radius_mm)
    masks = dict(raw)
    masks["margin"] = occupancy & ~obstacle
    free = ~occupancy
    if not free.any():
        raise _no_free_voxel(catheter_radius_mm)
    brain = ~raw["outside_brain"] if "outside_brain" in raw else np.ones(shape, dtype=bool)
    if depth is None:
        depth = distance_in_window_mm(~brain, spacing, brain_window(~brain), 0.0)
    shell = _entry_shell(free, depth, spacing, catheter_radius_mm)
    del depth           # 67 MB on a 256^3 grid, not needed by the convexity's own distance maps
    masks["entry"] = _entry_rules(shell, brain, spacing, index_to_ras, catheter_radius_mm, entry_min_height_mm,
                                  centroid_ras, metadata)
    masks["target"] = (target & free) if target is not None else np.zeros(shape, dtype=bool)
    metadata = dict(metadata)
    metadata["entry_min_height_mm"] = entry_min_height_mm
    if target is not None and target.any() and not masks["target"].any():
        metadata["warning"] = "the target region lies entirely inside obstacles or the safety margin"
    return OccupancyGrid(occupancy=occupancy, clearance_mm=clearance, masks=masks, index_to_ras=index_to_ras,
                         catheter_radius_mm=float(catheter_radius_mm), metadata=metadata, nogo_clearance_mm=nogo)


# --------------------------------------------------------------------------------------------
# Building from images
# --------------------------------------------------------------------------------------------
def _as_image(value: sitk.Image | str | os.PathLike, role: str) -> tuple[sitk.Image, str]:
    """The image and where it came from (a DICOM folder with the series UID it was read from)."""
    if isinstance(value, sitk.Image):
        from .readers import validate_image
        image = validate_image(value, role)
        source = (image.GetMetaData("CatheterRLPlanner_Source") if image.HasMetaDataKey("CatheterRLPlanner_Source")
                  else "<in memory>")
    else:
        image, source = read_image(value, role), str(value)
    if image.HasMetaDataKey("CatheterRLPlanner_DICOMSeries"):
        source = f"{source} (DICOM series {image.GetMetaData('CatheterRLPlanner_DICOMSeries')})"
    return image, source


def build_grid(t1: sitk.Image | str | os.PathLike, tof: sitk.Image | str | os.PathLike,
               cst: CstInput | sitk.Image | str | os.PathLike | None = None,
               target: TargetSpec | None = None, config: GridConfig | None = None,
               structures_file: str | os.PathLike | None = None) -> OccupancyGrid:
    """Build the 3D occupancy grid from a T1, a ToF and optionally the CST and a target region."""
    config = config or GridConfig()
    config.validate()
    # The images and their masks at native resolution are gone once the structures are on the grid.
    raw, target_mask, reference, centroid_ras, margins, metadata = _structures_on_grid(
        t1, tof, cst, target, config, structures_file)
    grid = assemble_grid(raw, target_mask, reference.ijk_to_ras, config.catheter_radius_mm, metadata,
                         entry_min_height_mm=config.entry_min_height_mm, centroid_ras=centroid_ras,
                         margins_mm=margins)
    if config.entry_zone is not None and not grid.masks["entry"].any():
        from .regions import empty_zone_error, nearest_entry_ras
        unzoned = dict(grid.metadata)
        unzoned.pop("entry_zone")
        everywhere = _entry_mask(~grid.masks["outside_brain"], grid.free, grid.spacing_mm, grid.index_to_ras,
                                 grid.catheter_radius_mm, grid.metadata.get("entry_min_height_mm"), centroid_ras,
                                 rules=unzoned)
        raise empty_zone_error(metadata["entry_zone"], nearest_entry_ras(grid, [float(v) for v in config.entry_zone[:3]], everywhere))
    return grid


def _structures_on_grid(t1, tof, cst, target: TargetSpec | None, config: GridConfig,
                        structures_file) -> tuple[dict, np.ndarray | None, ImageGeometry, np.ndarray, dict, dict]:
    """The raw structure masks on the reference grid, the target mask, the reference grid, the
    brain's centroid, the structures' margins and the grid's metadata."""
    from .readers import read_cst

    t1_image, t1_source = _as_image(t1, "T1")
    tof_image, tof_source = _as_image(tof, "ToF")
    if isinstance(cst, (str, os.PathLike)):
        cst = read_cst(cst, tube_radius_mm=config.cst_tube_radius_mm)
    elif isinstance(cst, sitk.Image):
        cst = CstInput(mask_image=cst, source="<in memory>")

    t1_bounds, tof_bounds = image_bounds_ras(t1_image), image_bounds_ras(tof_image)
    if not boxes_overlap(t1_bounds, tof_bounds):
        raise NoOverlapError(f"the T1 (RAS {_point_text(t1_bounds[0], 1)} to {_point_text(t1_bounds[1], 1)}) and the ToF "
                             f"(RAS {_point_text(tof_bounds[0], 1)} to {_point_text(tof_bounds[1], 1)}) do not overlap in "
                             "physical space; register them or check their headers")
    if cst is not None and not boxes_overlap(t1_bounds, cst.bounds_ras()):
        raise NoOverlapError("the CST does not overlap the T1 in physical space; register it to the T1 "
                             "or check its coordinate system (RAS/LPS)")

    brain = brain_mask_from_t1(t1_image, config.t1_threshold)
    vessels = vessel_mask_from_tof(tof_image, brain, config.tof_threshold, config.min_vessel_island_mm3)

    centroid_ras = brain.geometry.ijk_to_ras_points(np.argwhere(brain.mask).mean(axis=0))
    centre = np.asarray(config.centre_ras, dtype=float) if config.centre_ras is not None else centroid_ras
    reference = ImageGeometry.centred_cube(centre, config.extent_mm, config.spacing_mm)

    brain_on_grid = resample_mask(brain.mask, brain.geometry, reference, mode="majority")
    raw = {
        "outside_brain": ~brain_on_grid,
        "vessels": resample_mask(vessels.mask, vessels.geometry, reference, mode="conservative"),
    }
    anatomy: dict = {}
    if config.ventricles or config.sulci:
        from .segmentation import csf_from_t1
        csf = csf_from_t1(t1_image, brain)
        anatomy["csf"] = csf.stats()
        if config.ventricles:
            raw["ventricles"] = resample_mask(csf.ventricles, csf.geometry, reference, mode="majority") & brain_on_grid
        if config.sulci:
            raw["sulci"] = resample_mask(csf.sulci, csf.geometry, reference, mode="majority") & brain_on_grid
    if config.avoid:
        from .structures import avoid_mask_on
        raw["avoid"] = np.zeros(reference.shape, dtype=bool)
        for spec in config.avoid:
            raw["avoid"] |= avoid_mask_on(reference, spec)
        anatomy["avoid"] = [spec.describe() for spec in config.avoid]
    if cst is None:
        raw["cst"] = np.zeros(reference.shape, dtype=bool)
    elif cst.mask_image is not None:
        cst_geometry = ImageGeometry.from_sitk(cst.mask_image)
        raw["cst"] = resample_mask(array_from_sitk(cst.mask_image) != 0, cst_geometry, reference,
                                   mode="conservative")
    else:
        raw["cst"] = rasterize_tubes(cst.streamlines_ras, cst.tube_radius_mm, reference)

    target_mask = target_mask_on(reference, target, structures_file) if target is not None else None
    margins = margins_for(list(raw) + (["midline"] if config.midline else []), config.margin_mm,
                          {**config.margins_mm, **{"avoid": spec.margin_mm for spec in config.avoid
                                                   if spec.margin_mm is not None}})
    hemisphere = None
    if config.midline:
        anatomy["midline"], hemisphere = _midline(raw, brain, t1_image, brain_on_grid, reference, target_mask,
                                                  margins["midline"], config)
        if anatomy["midline"].get("excepted"):
            margins.pop("midline")
    metadata = {
        "inputs": {"t1": t1_source, "tof": tof_source, "cst": cst.source if cst is not None else None,
                   "target": target.describe() if target is not None else None},
        "thresholds": {"t1": brain.threshold, "t1_automatic": brain.automatic,
                       "tof": vessels.threshold, "tof_automatic": vessels.automatic},
        "config": {**asdict(config), "avoid": [spec.describe() for spec in config.avoid],
                   "midline_plane": config.midline_plane.to_dict() if config.midline_plane is not None else None},
        "brain_centroid_ras": [float(c) for c in centroid_ras],
        "anatomy": anatomy,
        **({"entry_hemisphere": hemisphere} if hemisphere else {}),
    }
    if config.entry_zone is not None:
        zone = [float(v) for v in config.entry_zone]
        metadata["entry_zone"] = {"centre_ras": zone[:3], "radius_mm": zone[3]}
    if structures_file is not None:
        # The named structures' centres, for 'plan --target NAME' and 'info --grid'.
        metadata["structures"] = {name: {"centre_ras": [round(float(v), 3) for v in entry["centre_ras"]],
                                         "radius_mm": round(float(entry.get("radius_mm", 0.0)), 3)}
                                  for name, entry in load_structures(structures_file).items()
                                  if isinstance(entry, dict) and "centre_ras" in entry}
    return raw, target_mask, reference, centroid_ras, margins, metadata


def _midline(raw: dict, brain, t1_image: sitk.Image, brain_on_grid: np.ndarray, reference: ImageGeometry,
             target_mask, margin_mm: float, config: GridConfig) -> tuple[dict, dict | None]:
    """Add the midline slab to ``raw`` (unless the target lies at the midline); its description, and
    the hemisphere entries must lie in (the plane and the target's side; None without a target)."""
    from .midline import midsagittal_plane
    from .structures import MIDLINE_TARGET_EXCEPTION_MM, midline_slab

    plane = config.midline_plane
    if plane is None:
        plane = midsagittal_plane(brain.mask, brain.geometry, array_from_sitk(t1_image))
    info = {"plane": plane.to_dict(), "source": "given" if config.midline_plane is not None else "estimated"}
    if target_mask is None or not target_mask.any():
        raw["midline"] = midline_slab(plane, reference.ijk_to_ras, reference.shape, brain_on_grid)
        return info, None
    offset_mm = float(plane.signed_distance_mm(reference.ijk_to_ras_points(np.argwhere(target_mask).mean(axis=0))))
    info["target_offset_mm"] = round(abs(offset_mm), 2)
    if abs(offset_mm) < config.catheter_radius_mm + margin_mm + MIDLINE_TARGET_EXCEPTION_MM:
        info["excepted"] = (f"the target lies {abs(offset_mm):.1f} mm from the midline, within radius + margin + "
                            f"{MIDLINE_TARGET_EXCEPTION_MM:g} mm: paths may cross it")
        return info, None
    raw["midline"] = midline_slab(plane, reference.ijk_to_ras, reference.shape, brain_on_grid)
    side = 1.0 if offset_mm > 0 else -1.0
    info["target_side"] = "right" if side > 0 else "left"
    return info, {**plane.to_dict(), "sign": side}


# --------------------------------------------------------------------------------------------
# Saving and loading
# --------------------------------------------------------------------------------------------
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
        listed = set(json.loads((folder / "grid.json").read_text()).get("files", [])) | {"grid.json"}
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


class PreparedGrids:
    """A per-grid preparation (a planner's, the renderer's surfaces), kept for the grid it was made
    for, one grid at a time.

    ``get(grid, build)`` returns the prepared value of ``grid``, building it with ``build(grid)``
    only when the grid is new; the grid object itself is the key (held, so its id is never reused).
    """

    def __init__(self) -> None:
        self._grid = None
        self._value = None
        self.builds = 0

    def get(self, grid: OccupancyGrid, build):
        if self._grid is not grid:
            self._value = build(grid)
            self._grid = grid
            self.builds += 1
        return self._value


__all__ = ["GridConfig", "LABELS", "OccupancyGrid", "PreparedGrids", "TargetSpec", "assemble_grid", "build_grid", "load_grid",
           "parse_target", "save_grid", "sphere_mask"]
