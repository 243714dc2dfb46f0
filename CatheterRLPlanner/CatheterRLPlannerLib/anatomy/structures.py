"""The no-go structures a path must avoid, their safety margins, and the clearance map they give.

Every structure is a boolean mask on the grid. A path is feasible when, for every structure s, its
distance to s is at least the catheter's radius plus s's margin. The grid's clearance map folds
the margins in: ``clearance = min_s (distance to s - margin_s)``, clipped at 0, so a planner that
keeps ``clearance >= radius`` keeps every structure's own margin. A minimum of distance maps less
constants is still 1-Lipschitz, which the curve certification relies on.

The brain boundary (``outside_brain``) has no margin: the catheter enters through it, and must
only stay inside the brain by its radius. Every other structure's margin holds everywhere, the
entry included.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import EmptyMaskError, NoOverlapError, PlannerInputError

# Structures of the anatomy, in the order a voxel in several of them is labelled.
NOGO_STRUCTURES = ("vessels", "cst", "ventricles", "avoid", "midline", "sulci")
BOUNDARY = "outside_brain"
RAW_STRUCTURES = NOGO_STRUCTURES + (BOUNDARY,)

# The default safety margin beyond the catheter radius (mm) for every no-go structure: the order
# of segmentation, registration and tracking errors, 1-2 mm each (docs/anatomy.md has the choice's
# measurements).
DEFAULT_MARGIN_MM = 1.0
MAX_MARGIN_MM = 20.0
# A target this close to the midline plane (beyond radius and margin) cannot be reached without
# touching it: the grid then leaves the midline out and says so.
MIDLINE_TARGET_EXCEPTION_MM = 5.0
# The no-go clearance is kept this many voxels around the brain: catheter points lie inside it, and
# their linear interpolation reads voxels at most one away.
NOGO_BAND_VOXELS = 2


def check_margin(value: float, what: str = "margin") -> float:
    value = float(value)
    if not (math.isfinite(value) and 0.0 <= value <= MAX_MARGIN_MM):
        raise PlannerInputError(f"a {what} must be in [0, {MAX_MARGIN_MM:g}] mm, got {value}")
    return value


@dataclass(frozen=True)
class AvoidSpec:
    """A user's no-go structure: the voxels of ``labels`` (values or segment names; all non-zero
    when empty) in a label map or Slicer segmentation, kept ``margin_mm`` away (None: the default)."""

    path: str
    labels: tuple = ()
    margin_mm: float | None = None

    def describe(self) -> str:
        text = self.path + (":" + ",".join(str(v) for v in self.labels) if self.labels else "")
        return text + (f"@{self.margin_mm:g}mm" if self.margin_mm is not None else "")


def parse_avoid(text: str) -> AvoidSpec:
    """``FILE[:LABELS][@MARGIN_MM]``: LABELS is a comma list of label values or segment names."""
    text = text.strip()
    margin = None
    match = re.fullmatch(r"(.*)@([^@:]*)", text)
    if match:
        text, margin_text = match.group(1), match.group(2)
        try:
            margin = check_margin(float(margin_text), "structure margin")
        except ValueError as error:
            if isinstance(error, PlannerInputError):
                raise
            raise PlannerInputError(f"--avoid margin '{margin_text}' is not a number of mm") from None
    path_text, labels_text = text, ""
    if not Path(text).exists() and ":" in text:
        path_text, _, labels_text = text.rpartition(":")
    if not Path(path_text).is_file():
        raise PlannerInputError(f"--avoid file '{path_text}' does not exist (give FILE[:LABELS][@MARGIN_MM])")
    labels: list = []
    for item in filter(None, (part.strip() for part in labels_text.split(","))):
        labels.append(int(item) if re.fullmatch(r"\d+", item) else item)
    return AvoidSpec(path=path_text, labels=tuple(labels), margin_mm=margin)


def avoid_mask_on(reference, spec: AvoidSpec) -> np.ndarray:
    """The structure of ``spec`` carried onto the reference geometry (conservatively: any voxel of it)."""
    from .geometry import ImageGeometry, array_from_sitk
    from .readers import boxes_overlap, read_label_image, read_segmentation_mask
    from .segmentation import resample_mask

    names = [label for label in spec.labels if isinstance(label, str)]
    values = [label for label in spec.labels if not isinstance(label, str)]
    if spec.path.endswith(".seg.nrrd"):
        if values:
            raise PlannerInputError(f"--avoid {spec.describe()}: a Slicer segmentation's segments are chosen by name")
        masks = []
        for name in names or [None]:
            image = read_segmentation_mask(spec.path, [name] if name else None, role="--avoid segmentation")
            masks.append((image, array_from_sitk(image) != 0, name or "all segments"))
    else:
        if names:
            raise PlannerInputError(f"--avoid {spec.describe()}: a label map's structures are chosen by value, "
                                    f"not by name ({', '.join(names)})")
        image = read_label_image(spec.path, role="--avoid label map")
        array = array_from_sitk(image)
        masks = [(image, array == value, f"label {value}") for value in values] if values else \
            [(image, array != 0, "its non-zero labels")]
    out = np.zeros(reference.shape, dtype=bool)
    for image, mask, what in masks:
        if not mask.any():
            present = "" if spec.path.endswith(".seg.nrrd") else \
                f"; its labels are {sorted(int(v) for v in np.unique(array_from_sitk(image)) if v)[:20]}"
            raise EmptyMaskError(f"--avoid {spec.describe()}: {what} has no voxel{present}")
        source = ImageGeometry.from_sitk(image)
        if not boxes_overlap(source.bounds_ras(), reference.bounds_ras()):
            raise NoOverlapError(f"--avoid {spec.describe()} does not overlap the grid in physical space; register it "
                                 "to the T1 or check its header")
        carried = resample_mask(mask, source, reference, mode="conservative")
        if not carried.any():
            raise EmptyMaskError(f"--avoid {spec.describe()}: {what} lies outside the grid")
        out |= carried
    return out


def midline_slab(plane, index_to_ras: np.ndarray, shape: tuple[int, ...], inside: np.ndarray) -> np.ndarray:
    """The voxels of ``inside`` whose centre lies within half a voxel of the plane: a wall that no
    continuous path crosses without coming within sqrt(ndim) / 2 voxels of one of its centres."""
    ndim = len(shape)
    normal = np.asarray(plane.normal_ras, float)
    # Signed distance is affine in the index: d(ijk) = (A ijk + o) . n - offset.
    gradient = index_to_ras[:3, :ndim].T @ normal
    base = float(index_to_ras[:3, ndim] @ normal - plane.offset_mm)
    axes = np.meshgrid(*[np.arange(n, dtype=np.float32) for n in shape], indexing="ij", sparse=True)
    distance = sum(axis * np.float32(g) for axis, g in zip(axes, gradient)) + np.float32(base)
    # Half the largest change of the distance per voxel step: every row of voxels along the axis
    # most normal to the plane has a voxel in the slab where it crosses.
    half = 0.5 * float(np.max(np.abs(gradient)))
    return (np.abs(distance) <= half) & inside


def margins_for(present: list[str], default_mm: float, overrides: dict | None) -> dict[str, float]:
    """Each present structure's margin: the boundary 0, an override where given, else the default."""
    overrides = dict(overrides or {})
    out = {}
    for name in present:
        if name == BOUNDARY:
            out[name] = 0.0
        else:
            out[name] = check_margin(overrides.get(name, default_mm), f"margin for {name}")
    return out


def clearance_maps(raw: dict[str, np.ndarray], margins_mm: dict[str, float], spacing_mm: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(clearance, no-go clearance, depth): min over structures of (distance - margin), clipped at
    0, over every structure and over the no-go structures alone (inf where there are none), and the
    distance to the brain boundary (inf without one).

    One distance transform per distinct margin: the structures sharing a margin are one mask. With
    a brain boundary the transforms run on the box of the brain and the structures
    (:func:`.segmentation.brain_window`), and the no-go clearance is kept within
    :data:`NOGO_BAND_VOXELS` of the brain, which holds every catheter point and every voxel its
    interpolation reads; beyond, it reads inf (and its file stays small). The clearance and the
    depth are exact everywhere."""
    from .segmentation import brain_window, distance_in_window_mm

    shape = next(iter(raw.values())).shape
    groups: dict[tuple[float, bool], np.ndarray] = {}
    for name, mask in raw.items():
        if not mask.any():
            continue
        key = (float(margins_mm.get(name, 0.0)), name == BOUNDARY)
        groups[key] = groups[key] | mask if key in groups else mask.copy()
    window = brain_window(raw[BOUNDARY], *(mask for name, mask in raw.items() if name != BOUNDARY)) \
        if BOUNDARY in raw else None
    maps: dict[bool, np.ndarray] = {}       # in place: each map is a 256^3 float array of 67 MB
    for (margin, is_boundary), mask in groups.items():
        distance = distance_in_window_mm(mask, spacing_mm, window, np.inf)
        distance -= np.float32(margin)
        if is_boundary in maps:
            np.minimum(maps[is_boundary], distance, out=maps[is_boundary])
        else:
            maps[is_boundary] = distance
        del distance
    nogo = maps.get(False, np.full(shape, np.inf, dtype=np.float32))
    boundary = maps.get(True, np.full(shape, np.inf, dtype=np.float32))
    np.maximum(nogo, 0.0, out=nogo)
    if window is not None and False in maps:
        nogo[~brain_band(raw[BOUNDARY], window)] = np.inf
    clearance = np.maximum(boundary, 0.0)
    np.minimum(clearance, nogo, out=clearance)
    return clearance, nogo, boundary


def brain_band(outside_brain: np.ndarray, window: tuple[slice, ...]) -> np.ndarray:
    """The brain and the voxels within :data:`NOGO_BAND_VOXELS` of it (26-connected steps); the
    brain lies inside ``window``, which leaves the band's room."""
    from scipy import ndimage

    band = np.zeros(outside_brain.shape, dtype=bool)
    structure = np.ones((3,) * outside_brain.ndim, dtype=bool)
    band[window] = ndimage.binary_dilation(~outside_brain[window], structure=structure, iterations=NOGO_BAND_VOXELS)
    return band


def structure_distances_mm(grid, points_ras: np.ndarray, names=RAW_STRUCTURES) -> dict[str, float | None]:
    """The smallest distance (mm) from RAS points to each structure's voxel centres (None for a
    structure the grid does not have). A k-d tree of each structure's surface voxels is built once
    per grid and kept on it."""
    points = np.asarray(points_ras, float).reshape(-1, 3)
    return {name: None if tree is None else float(tree.query(points, k=1)[0].min())
            for name, tree in structure_trees(grid, names).items()}


def structure_trees(grid, names=RAW_STRUCTURES) -> dict:
    """A k-d tree (RAS mm) of each structure's surface voxel centres (None for a structure the grid
    does not have), built once per grid and kept on it: from outside a structure, its nearest voxel
    centre is a surface voxel's."""
    from scipy import ndimage
    from scipy.spatial import cKDTree

    trees = grid.__dict__.setdefault("_structure_trees", {})
    ndim = grid.ndim
    for name in names:
        if name not in trees:
            mask = grid.masks.get(name)
            if mask is None or not mask.any():
                trees[name] = None
            else:
                surface = mask & ~ndimage.binary_erosion(mask, border_value=1)
                cells = np.argwhere(surface if surface.any() else mask).astype(float)
                trees[name] = cKDTree(cells @ grid.index_to_ras[:3, :ndim].T + grid.index_to_ras[:3, ndim])
    return {name: trees[name] for name in names}


__all__ = ["AvoidSpec", "BOUNDARY", "DEFAULT_MARGIN_MM", "NOGO_STRUCTURES", "RAW_STRUCTURES", "avoid_mask_on",
           "check_margin", "clearance_maps", "margins_for", "midline_slab", "parse_avoid", "structure_distances_mm",
           "structure_trees"]
