"""The occupancy grid every planner shares: occupancy, the clearance map, the structures' masks and
the entry and target regions, assembled from raw structure masks (:func:`assemble_grid`).

A voxel is occupied when it is a raw obstacle or its clearance is under the catheter's radius, so a
planner may treat the catheter as a point. ``clearance_mm`` is the smallest, over the structures, of
the Euclidean distance from each voxel centre to the structure's nearest voxel centre less the
structure's safety margin (:func:`.structures.clearance_maps`; the brain boundary has none).
Building a grid from images is :mod:`.build`; saving and loading it, :mod:`.grid_io`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import EmptyMaskError, InObstacleError, OutsideGridError, PlannerInputError
from .geometry import LPS_TO_RAS
from .segmentation import brain_window, distance_in_window_mm
from .structures import BOUNDARY, RAW_STRUCTURES, clearance_maps


# Label values of labels.nrrd. A voxel belonging to several structures shows the first in this order.
LABELS = {"free": 0, "vessels": 1, "cst": 2, "outside_brain": 3, "margin": 4, "target": 5, "entry": 6,
          "ventricles": 7, "sulci": 8, "midline": 9, "avoid": 10}
LABEL_PRIORITY = ("vessels", "cst", "ventricles", "avoid", "midline", "sulci", "outside_brain", "margin", "target",
                  "entry")
# 2: grid.json holds a manifest of the files; 3: no-go anatomy and margins; 4: entries on the brain's
# closed hull (the files are those of 3; the version keys the cohort's grid cache).
GRID_FORMAT_VERSION = 4


def point_text(point, decimals: int = 2) -> str:
    return "(" + ", ".join(f"{float(v):.{decimals}f}" for v in np.asarray(point, dtype=float).ravel()) + ")"


# Margins raised after an exact margin check go up in these steps; the raised grids a batch shares are
# kept within this much memory (a 2 mm grid's take 25 MB each, a 1 mm grid's 200 MB), 2 to 16 of them.
RAISE_STEP_MM = 0.25
RAISED_MEMORY_MB = 1024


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
            raise PlannerInputError(f"{role} RAS {point_text(ras)} is not a finite point")
        index = self.ras_to_index_points(ras)
        lo, hi = self.bounds_ras()
        if not self.contains_index(index)[0]:
            raise OutsideGridError(f"{role} RAS {point_text(ras)} lies outside the grid "
                                   f"(RAS bounds {point_text(lo, 1)} to {point_text(hi, 1)})")
        if self.ndim == 2:
            off_plane = float(self.distance_from_plane_mm(ras))
            if off_plane > 0.5 * float(self.metadata.get("slice_spacing_mm", self.spacing_mm.max())) + 1e-6:
                raise OutsideGridError(f"{role} RAS {point_text(ras)} is {off_plane:.1f} mm off the "
                                       "2D map's plane; give a point on the slice")
        cell = tuple(int(v) for v in np.round(index))
        if require_free and self.occupancy[cell]:
            structure = self.structure_at(cell)
            raise InObstacleError(f"{role} RAS {point_text(ras)} lies in an obstacle ({structure}, "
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
        masks["entry"] = entry_region_mask(brain, free, self.spacing_mm, self.index_to_ras, radius_mm,
                                     self.metadata.get("entry_min_height_mm", 0.0),
                                     np.asarray(centre) if centre is not None else None, rules=self.metadata)
        masks["target"] = self.masks["target"] & free if "target" in self.masks else np.zeros(self.shape, bool)
        metadata = {**self.metadata, "remargined_from_radius_mm": float(self.catheter_radius_mm)}
        return OccupancyGrid(occupancy=occupancy, clearance_mm=self.clearance_mm, masks=masks,
                             index_to_ras=self.index_to_ras, catheter_radius_mm=radius_mm, metadata=metadata,
                             nogo_clearance_mm=self.nogo_clearance_mm)

    def with_margins_raised(self, raises_mm: dict[str, float]) -> "OccupancyGrid":
        """This grid with the margins of the no-go structures in ``raises_mm`` larger by their values
        (mm). The clearance map is interpolated between voxel centres, so a path it certifies can
        come inside a margin by exact distance; the planners then plan again on such a grid
        (:func:`..planning.measure.plan_and_measure`), raising the margin of the structure the path
        came too near, and no other: an entry sits on a gyral crown as near the sulci as their
        margin allows. The last few are kept on the grid (:data:`RAISED_MEMORY_MB`)."""
        for name, value in raises_mm.items():
            if name not in self.masks or name == BOUNDARY or not float(value) > 0:
                raise PlannerInputError(f"a no-go structure's margin is raised by a positive amount, got {name} "
                                        f"{value} mm")
        # In steps of RAISE_STEP_MM (up, never down): the plans of a batch share a few raised grids
        # and the planners' preparations for them.
        key = tuple(sorted((name, round(math.ceil(float(value) / RAISE_STEP_MM - 1e-9) * RAISE_STEP_MM, 4))
                           for name, value in raises_mm.items()))
        cache = self.__dict__.setdefault("_raised", {})
        if key not in cache:
            nogo = np.array(self.nogo_clearance(), dtype=np.float32)
            for name, value in key:
                raised = self._structure_distance_mm(name) - np.float32(self.margins_mm.get(name, 0.0) + value)
                np.minimum(nogo, np.maximum(raised, np.float32(0.0)), out=nogo)
            clearance = np.minimum(self.clearance_mm, nogo)
            obstacle = self.__dict__.get("_raw_obstacle")
            if obstacle is None:
                obstacle = self.__dict__["_raw_obstacle"] = self.raw_obstacle()
            occupancy = obstacle | (clearance < self.catheter_radius_mm)
            masks = dict(self.masks)
            masks["margin"] = occupancy & ~obstacle
            for name in ("entry", "target"):
                if name in masks:
                    masks[name] = masks[name] & ~occupancy
            raised_by = dict(key)
            margins = {name: value + raised_by.get(name, 0.0) for name, value in self.margins_mm.items()}
            metadata = {**self.metadata, "margins_mm": margins, "margins_raised_mm": raised_by}
            kept = int(np.clip(RAISED_MEMORY_MB * 2 ** 20 // (12 * self.occupancy.size), 2, 16))
            while len(cache) >= kept:
                cache.pop(next(iter(cache)))
            cache[key] = OccupancyGrid(occupancy=occupancy, clearance_mm=clearance, masks=masks,
                                       index_to_ras=self.index_to_ras, catheter_radius_mm=self.catheter_radius_mm,
                                       metadata=metadata, nogo_clearance_mm=nogo)
        return cache[key]

    def _structure_distance_mm(self, name: str) -> np.ndarray:
        """The distance (mm) to one structure's voxels, on the brain's box (inf beyond it); kept."""
        distances = self.__dict__.setdefault("_structure_distances", {})
        if name not in distances:
            mask = self.masks[name]
            window = brain_window(self.masks[BOUNDARY], mask) if BOUNDARY in self.masks else None
            distances[name] = distance_in_window_mm(mask, self.spacing_mm, window, np.inf).astype(np.float32)
        return distances[name]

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


def entry_region_mask(brain: np.ndarray, free: np.ndarray, spacing: np.ndarray, index_to_ras: np.ndarray,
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
