"""Building the occupancy grid (:mod:`.grid`) from the anatomy: the grid's configuration, target
regions, and the pipeline from images.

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

from ..errors import EmptyMaskError, InputReadError, NoOverlapError, OutsideGridError, PlannerInputError
from .geometry import ImageGeometry, array_from_sitk
from .grid import OccupancyGrid, assemble_grid, entry_region_mask, point_text
from .rasterize import rasterize_tubes
from .readers import CstInput, boxes_overlap, image_bounds_ras, read_image, read_label_image
from .segmentation import brain_mask_from_t1, resample_mask, vessel_mask_from_tof
from .structures import DEFAULT_MARGIN_MM, NOGO_STRUCTURES, AvoidSpec, check_margin, margins_for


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
        return json.loads(path.read_text(encoding="utf-8"))["structures"]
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
        raise OutsideGridError(f"target centre RAS {point_text(centre)} lies outside the grid "
                               f"(RAS bounds {point_text(reference.bounds_ras()[0], 1)} to "
                               f"{point_text(reference.bounds_ras()[1], 1)})")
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
        everywhere = entry_region_mask(~grid.masks["outside_brain"], grid.free, grid.spacing_mm, grid.index_to_ras,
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
        raise NoOverlapError(f"the T1 (RAS {point_text(t1_bounds[0], 1)} to {point_text(t1_bounds[1], 1)}) and the ToF "
                             f"(RAS {point_text(tof_bounds[0], 1)} to {point_text(tof_bounds[1], 1)}) do not overlap in "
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
