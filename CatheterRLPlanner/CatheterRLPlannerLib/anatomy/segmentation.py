"""Thresholding of the T1 (brain) and ToF (vessels), and resampling of masks onto the reference grid.

Masks are computed at each input's native resolution, where thin vessels are still resolved, and only
then carried onto the reference grid (see :func:`resample_mask`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import SimpleITK as sitk
from scipy import ndimage

from ..errors import EmptyMaskError
from .geometry import ImageGeometry, array_from_sitk, sitk_from_array

# Vessel threshold: median + VESSEL_ROBUST_SIGMAS * robust sigma of the ToF inside the brain.
VESSEL_ROBUST_SIGMAS = 6.0
MAD_TO_SIGMA = 1.4826


@dataclass
class ThresholdResult:
    mask: np.ndarray          # bool [i, j, k] on the input's own grid
    geometry: ImageGeometry   # that grid
    threshold: float
    automatic: bool


def otsu_threshold(values: np.ndarray, bins: int = 256) -> float:
    """Otsu's threshold (maximum between-class variance) of a sample of intensities."""
    values = np.asarray(values, dtype=float).ravel()
    lo, hi = float(values.min()), float(values.max())
    if hi <= lo:
        return lo
    counts, edges = np.histogram(values, bins=bins, range=(lo, hi))
    centres = 0.5 * (edges[:-1] + edges[1:])
    weight_low = np.cumsum(counts)
    weight_high = weight_low[-1] - weight_low
    sum_low = np.cumsum(counts * centres)
    mean_low = sum_low / np.maximum(weight_low, 1)
    mean_high = (sum_low[-1] - sum_low) / np.maximum(weight_high, 1)
    between = weight_low * weight_high * (mean_low - mean_high) ** 2
    # Well-separated modes give a plateau of equal scores across the gap: take its middle.
    best = np.flatnonzero(between >= between.max() * (1.0 - 1e-9))
    return float(0.5 * (edges[best[0] + 1] + edges[best[-1] + 1]))


def robust_vessel_threshold(tof_values_in_brain: np.ndarray, sigmas: float = VESSEL_ROBUST_SIGMAS) -> float:
    """median + ``sigmas`` x 1.4826 x MAD of ToF intensities inside the brain.

    Vessels fill a few percent of the brain, so the median and MAD describe the background tissue;
    at 6 robust sigmas Gaussian noise alone crosses the threshold about once in 10^9 voxels.
    """
    values = np.asarray(tof_values_in_brain, dtype=float).ravel()
    median = float(np.median(values))
    mad = float(np.median(np.abs(values - median)))
    return median + sigmas * MAD_TO_SIGMA * max(mad, 1e-6)


def largest_component(mask: np.ndarray) -> np.ndarray:
    labels, count = ndimage.label(mask, structure=np.ones((3, 3, 3), dtype=bool))
    if count <= 1:
        return labels > 0
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    return labels == int(np.argmax(sizes))


def remove_small_islands(mask: np.ndarray, min_voxels: int) -> np.ndarray:
    """Drop 26-connected components with fewer than ``min_voxels`` voxels."""
    if min_voxels <= 1:
        return mask.copy()
    labels, count = ndimage.label(mask, structure=np.ones((3, 3, 3), dtype=bool))
    if count == 0:
        return mask.copy()
    sizes = np.bincount(labels.ravel())
    keep = sizes >= min_voxels
    keep[0] = False
    return keep[labels]


def brain_mask_from_t1(t1: sitk.Image, threshold: float | None = None) -> ThresholdResult:
    """Brain = T1 above threshold (Otsu if none), its largest 26-connected component, holes filled."""
    values = array_from_sitk(t1)
    automatic = threshold is None
    if automatic:
        threshold = otsu_threshold(values)
    mask = values > threshold
    if not mask.any():
        raise EmptyMaskError(f"the T1 threshold {threshold:g} leaves no brain voxel (T1 range "
                             f"{values.min():g}..{values.max():g}); lower --t1-threshold")
    mask = largest_component(mask)
    mask = ndimage.binary_fill_holes(mask)
    return ThresholdResult(mask=mask, geometry=ImageGeometry.from_sitk(t1), threshold=float(threshold),
                           automatic=automatic)


def vessel_mask_from_tof(tof: sitk.Image, brain: ThresholdResult, threshold: float | None = None,
                         min_island_mm3: float = 2.0) -> ThresholdResult:
    """Vessels = ToF above threshold (robust automatic one if none), islands under ``min_island_mm3`` removed."""
    values = array_from_sitk(tof)
    tof_geometry = ImageGeometry.from_sitk(tof)
    automatic = threshold is None
    if automatic:
        brain_on_tof = resample_mask(brain.mask, brain.geometry, tof_geometry, mode="majority")
        if not brain_on_tof.any():
            raise EmptyMaskError("the ToF does not cover the brain found in the T1; "
                                 "check that both images are of the same patient and registered")
        threshold = robust_vessel_threshold(values[brain_on_tof])
    mask = values > threshold
    if not mask.any():
        raise EmptyMaskError(f"the ToF threshold {threshold:g} leaves no vessel voxel (ToF range "
                             f"{values.min():g}..{values.max():g}); lower --tof-threshold")
    min_voxels = int(np.ceil(min_island_mm3 / tof_geometry.voxel_volume_mm3))
    mask = remove_small_islands(mask, min_voxels)
    if not mask.any():
        raise EmptyMaskError(f"after removing islands under {min_island_mm3:g} mm^3 no vessel is left "
                             f"at ToF threshold {threshold:g}; lower the threshold")
    return ThresholdResult(mask=mask, geometry=tof_geometry, threshold=float(threshold), automatic=automatic)


def resample_mask(mask: np.ndarray, source: ImageGeometry, target: ImageGeometry, mode: str = "conservative"
                  ) -> np.ndarray:
    """Carry a boolean mask from one grid onto another through physical space.

    ``mode="majority"``: a target voxel is set when the linearly interpolated mask at its centre is
    at least 0.5 (right for large structures such as the brain or a target region).

    ``mode="conservative"``: a target voxel is set when any source voxel of the mask falls inside
    its footprint, so a 0.5 mm vessel in a 0.3 mm ToF is never lost on a 1 mm grid. Finer sources
    are max-pooled over one target voxel's width before nearest-neighbour sampling.
    """
    if mode not in ("conservative", "majority"):
        raise ValueError(f"unknown resampling mode {mode!r}")
    values = mask.astype(np.uint8)
    if mode == "conservative":
        # Source voxels per target voxel along each source axis (target voxel width seen along it).
        target_width_along_source = np.abs(source.direction_ras.T @ target.ijk_to_ras[:3, :3]).sum(axis=1)
        pool = np.maximum(1, np.ceil(target_width_along_source / source.spacing_mm - 1e-6).astype(int))
        if np.any(pool > 1):
            values = ndimage.maximum_filter(values, size=tuple(int(p) for p in pool), mode="constant")
    out = np.zeros(target.shape, dtype=bool)
    window = _target_window(values, source, target)
    if window is None:
        return out
    source_image = sitk_from_array(values if mode == "conservative" else values.astype(np.float32), source)
    interpolator = sitk.sitkNearestNeighbor if mode == "conservative" else sitk.sitkLinear
    output_type = sitk.sitkUInt8 if mode == "conservative" else sitk.sitkFloat32
    lo, hi = window
    resampled = sitk.Resample(source_image, target.sub_grid(lo, hi).to_sitk_reference(output_type),
                              sitk.Transform(), interpolator, 0.0, output_type)
    array = array_from_sitk(resampled)
    out[tuple(slice(a, b + 1) for a, b in zip(lo, hi))] = array >= 0.5 if mode == "majority" else array > 0
    return out


def _target_window(values: np.ndarray, source: ImageGeometry, target: ImageGeometry):
    """The target voxels (lowest and highest index) that can see a set source voxel, or None.

    Only they are resampled: a linear or nearest sample further than one source voxel from the
    mask's box is 0. A structure such as the ventricles covers a few percent of a 256^3 grid.
    """
    nonzero = [np.flatnonzero(np.any(values, axis=tuple(a for a in range(3) if a != axis))) for axis in range(3)]
    if any(index.size == 0 for index in nonzero):
        return None
    lo = np.array([index[0] for index in nonzero], dtype=float) - 1.0
    hi = np.array([index[-1] for index in nonzero], dtype=float) + 1.0
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    seen = target.ras_to_ijk_points(source.ijk_to_ras_points(corners))
    first = np.maximum(np.floor(seen.min(axis=0)).astype(int) - 1, 0)
    last = np.minimum(np.ceil(seen.max(axis=0)).astype(int) + 1, np.asarray(target.shape) - 1)
    if np.any(last < first):
        return None
    return first, last


def brain_window(outside_brain: np.ndarray, *structures: np.ndarray, pad: int = 2) -> tuple[slice, ...] | None:
    """The box of the brain and the given structures, grown by ``pad`` voxels (within the grid), or
    None when there is no brain.

    Every voxel beyond it is outside the brain, so distances to the outside of the brain (or to a
    set that contains it) computed on the box alone are exact: the box's faces are outside voxels,
    and any outside voxel beyond them has one on the faces at least as close. Distances to the
    structures computed on the box are exact inside it, since none of their voxels lies beyond.
    """
    inside = ~np.asarray(outside_brain, dtype=bool)
    for mask in structures:
        inside = inside | mask
    window = []
    for axis in range(inside.ndim):
        index = np.flatnonzero(np.any(inside, axis=tuple(a for a in range(inside.ndim) if a != axis)))
        if index.size == 0:
            return None
        window.append(slice(max(0, int(index[0]) - pad), min(inside.shape[axis], int(index[-1]) + pad + 1)))
    return tuple(window)


def distance_in_window_mm(mask: np.ndarray, spacing_mm: np.ndarray, window: tuple[slice, ...] | None,
                          beyond: float) -> np.ndarray:
    """:func:`distance_to_mask_mm` inside ``window``, and ``beyond`` outside it.

    Computed on the window alone when the mask has no voxel beyond it (exact inside), or when the
    mask holds every voxel beyond it (the outside of the brain, with :func:`brain_window`: exact
    everywhere, 0 beyond); otherwise computed whole and then set to ``beyond`` outside the window. On a 256^3 grid the brain's box is about a fifth
    of the voxels.
    """
    mask = np.asarray(mask, dtype=bool)
    if window is None:
        return distance_to_mask_mm(mask, spacing_mm)
    rest = np.ones(mask.shape, dtype=bool)
    rest[window] = False
    outside = mask[rest]
    if outside.all():         # the mask holds everything beyond the window: 0 there, exactly
        beyond = 0.0
    elif outside.any():
        distance = distance_to_mask_mm(mask, spacing_mm)
        distance[rest] = beyond
        return distance
    distance = np.full(mask.shape, beyond, dtype=np.float32)
    distance[window] = distance_to_mask_mm(mask[window], spacing_mm)
    return distance


def distance_to_mask_mm(mask: np.ndarray, spacing_mm: np.ndarray) -> np.ndarray:
    """Exact Euclidean distance (mm) from every voxel centre to the nearest voxel of ``mask``.

    Voxels inside the mask get 0. This is scipy's ``distance_transform_edt(~mask, sampling)``, computed
    with ITK's multi-threaded Maurer transform, about 8x faster on a 256^3 grid.
    """
    mask = np.asarray(mask, dtype=bool)
    if not mask.any():
        return np.full(mask.shape, np.inf, dtype=np.float32)
    # SimpleITK sees the [i, j, k] array as [z, y, x]: reverse the spacing to match.
    image = sitk.GetImageFromArray(mask.astype(np.uint8))
    image.SetSpacing([float(s) for s in np.asarray(spacing_mm, dtype=float)[::-1]])
    distance = sitk.SignedMaurerDistanceMap(image, insideIsPositive=False, squaredDistance=False,
                                            useImageSpacing=True, backgroundValue=0)
    return np.maximum(sitk.GetArrayFromImage(distance), 0.0).astype(np.float32)


# --------------------------------------------------------------------------------------------
# Cerebrospinal fluid: ventricles and sulci from the T1
# --------------------------------------------------------------------------------------------
# CSF is the T1's darkest tissue. Its threshold is a fraction of the grey-matter intensity, so a
# global gain does not move it; the fraction and the rules below were chosen on the template
# against the CSF of its own grey/white-matter maps (docs/anatomy.md).
CSF_FRACTION_OF_GREY = 0.70
# Ventricles are CSF cavities walled by white matter; sulcal CSF lies between grey-matter banks.
# Candidates are the CSF components below this depth, of at least this volume, whose shell is at
# least this fraction white matter.
VENTRICLE_MIN_DEPTH_MM = 6.0
VENTRICLE_MIN_VOLUME_MM3 = 500.0
VENTRICLE_MIN_WHITE_SHARE = 0.15
VENTRICLE_REGROW_MM = 4.0


def three_class_otsu(values: np.ndarray, bins: int = 128) -> tuple[float, float]:
    """Two thresholds splitting intensities into three classes of maximum between-class variance."""
    values = np.asarray(values, dtype=float).ravel()
    lo, hi = float(values.min()), float(values.max())
    if hi <= lo:
        return lo, lo
    counts, edges = np.histogram(values, bins=bins, range=(lo, hi))
    centres = 0.5 * (edges[:-1] + edges[1:])
    weight = np.cumsum(counts).astype(float)
    moment = np.cumsum(counts * centres)
    total_w, total_m = weight[-1], moment[-1]
    i, j = np.triu_indices(bins - 1, k=1)
    w0, w1, w2 = weight[i], weight[j] - weight[i], total_w - weight[j]
    m0, m1, m2 = moment[i], moment[j] - moment[i], total_m - moment[j]
    with np.errstate(divide="ignore", invalid="ignore"):
        score = np.where((w0 > 0) & (w1 > 0) & (w2 > 0),
                         m0 * m0 / w0 + m1 * m1 / np.maximum(w1, 1) + m2 * m2 / np.maximum(w2, 1), -np.inf)
    best = int(np.argmax(score))
    return float(edges[i[best] + 1]), float(edges[j[best] + 1])


@dataclass
class CsfResult:
    ventricles: np.ndarray    # bool on the T1's grid
    sulci: np.ndarray         # bool on the T1's grid: CSF inside the brain that is not ventricular
    geometry: ImageGeometry
    threshold: float          # T1 below this is CSF
    white_threshold: float    # T1 above this is white matter

    def stats(self) -> dict:
        voxel_ml = self.geometry.voxel_volume_mm3 / 1000.0
        return {"csf_threshold": self.threshold, "white_matter_threshold": self.white_threshold,
                "ventricles_ml": round(float(self.ventricles.sum()) * voxel_ml, 3),
                "sulci_ml": round(float(self.sulci.sum()) * voxel_ml, 3)}


def csf_from_t1(t1: sitk.Image, brain: ThresholdResult) -> CsfResult:
    """Ventricles and sulcal CSF inside the brain mask of a T1 (on the T1's own grid).

    1. Three-class Otsu on the brain's intensities gives the grey- and white-matter classes; CSF is
       darker than :data:`CSF_FRACTION_OF_GREY` times the grey class's mean.
    2. The CSF deeper than :data:`VENTRICLE_MIN_DEPTH_MM` below the brain surface splits into
       components (6-connected); a component of at least :data:`VENTRICLE_MIN_VOLUME_MM3` whose
       two-voxel shell of non-CSF brain is at least :data:`VENTRICLE_MIN_WHITE_SHARE` white matter
       is a ventricle (sulcal CSF is walled by grey matter). The ventricles are then regrown into
       the CSF within :data:`VENTRICLE_REGROW_MM`, the part the depth cut took off.
    3. Every other CSF voxel inside the brain is sulcal.
    """
    values = array_from_sitk(t1).astype(np.float32)
    geometry = brain.geometry
    inside = values[brain.mask]
    low, high = three_class_otsu(inside)
    grey = inside[(inside > low) & (inside <= high)]
    grey_mean = float(grey.mean()) if grey.size else low
    threshold = CSF_FRACTION_OF_GREY * grey_mean
    csf = brain.mask & (values < threshold)
    # The depth only has to tell 6 mm from less: a distance map at half the resolution, read at
    # each voxel's coarse cell, is within a voxel of the exact one.
    depth = distance_to_mask_mm(~brain.mask[::2, ::2, ::2], 2.0 * geometry.spacing_mm)
    depth = depth[np.ix_(*[np.arange(n) // 2 for n in csf.shape])]
    core = csf & (depth >= VENTRICLE_MIN_DEPTH_MM)
    labels, count = ndimage.label(core)
    ventricles = np.zeros(csf.shape, dtype=bool)
    if count:
        sizes = np.bincount(labels.ravel())
        min_voxels = VENTRICLE_MIN_VOLUME_MM3 / geometry.voxel_volume_mm3
        white = values > high
        tissue = brain.mask & ~csf
        boxes = ndimage.find_objects(labels)
        for index in np.flatnonzero(sizes >= min_voxels):
            if index == 0:
                continue
            # The component's box grown by the shell's two voxels (the cut keeps the array's bounds).
            box = tuple(slice(max(0, b.start - 2), b.stop + 2) for b in boxes[index - 1])
            component = labels[box] == index
            shell = ndimage.binary_dilation(component, iterations=2) & tissue[box]
            if shell.any() and white[box][shell].mean() >= VENTRICLE_MIN_WHITE_SHARE:
                ventricles[box] |= component
        if ventricles.any():
            steps = max(1, int(round(VENTRICLE_REGROW_MM / float(geometry.spacing_mm.min()))))
            ventricles = ndimage.binary_dilation(ventricles, iterations=steps, mask=csf)
    return CsfResult(ventricles=ventricles, sulci=csf & ~ventricles, geometry=geometry, threshold=float(threshold),
                     white_threshold=float(high))
