"""Where a plan may start and end on a grid: the entry region's points, the nearest valid entry to a
point, the grid's own target point, and a summary a new user can pick points from.

The entry region is the grid's ``entry`` mask: free voxels in the outermost free shell of the brain,
on the target's side of the midline, above the brain's centroid, and inside the entry zone when one
was given (:class:`.grid.GridConfig`). Sulcal CSF and its margin are no-go, so every entry voxel lies
on a gyral crown.
"""

from __future__ import annotations

import numpy as np

from ..errors import EmptyMaskError

# How many spread-out entry points a summary lists (farthest-point order, so they cover the region).
SUMMARY_ENTRY_COUNT = 8
# The convexity is the surface of the brain closed by this radius (mm): it bridges sulci, the
# interhemispheric and transverse fissures and the cisterns, openings up to twice as wide, so an
# entry cannot sit at the mouth of a deep fissure next to the target (docs/anatomy.md, "Entries").
CONVEXITY_CLOSING_MM = 10.0
# The hull is computed on a grid of about this spacing (mm): it only has to be smooth, not fine.
CONVEXITY_SPACING_MM = 2.0


def convexity_depth_mm(brain: np.ndarray, spacing_mm: np.ndarray) -> tuple[np.ndarray, float]:
    """The depth (mm) of every voxel below the brain's closed hull (morphological closing by
    :data:`CONVEXITY_CLOSING_MM`, holes filled), and the hull's own resolution (mm), the tolerance
    of that depth. Computed on a coarser grid and read back by nearest cell."""
    from scipy import ndimage

    from .segmentation import distance_to_mask_mm

    spacing_mm = np.asarray(spacing_mm, float)
    factor = max(1, int(round(CONVEXITY_SPACING_MM / float(spacing_mm.max()))))
    coarse = brain[tuple(slice(None, None, factor) for _ in brain.shape)]
    coarse_spacing = spacing_mm * factor
    # Pad so the closing never meets the array's edge.
    pad = int(np.ceil(CONVEXITY_CLOSING_MM / coarse_spacing.min())) + 2
    padded = np.pad(coarse, pad)
    dilated = distance_to_mask_mm(padded, coarse_spacing) <= CONVEXITY_CLOSING_MM
    hull = ~(distance_to_mask_mm(~dilated, coarse_spacing) <= CONVEXITY_CLOSING_MM)
    hull = ndimage.binary_fill_holes(hull | padded)
    depth = distance_to_mask_mm(~hull, coarse_spacing)[tuple(slice(pad, -pad) for _ in brain.shape)]
    index = tuple(np.minimum(np.arange(n) // factor, depth.shape[axis] - 1) for axis, n in enumerate(brain.shape))
    return depth[np.ix_(*index)], float(coarse_spacing.max())


def entry_cells(grid, mask: np.ndarray | None = None) -> np.ndarray:
    """The entry region's cells (or those of ``mask``), (N, ndim) grid indices."""
    mask = grid.masks.get("entry") if mask is None else mask
    return np.argwhere(mask) if mask is not None else np.zeros((0, grid.ndim), int)


def entry_points_ras(grid, mask: np.ndarray | None = None) -> np.ndarray:
    """The entry region's voxel centres (or those of ``mask``) in RAS (N, 3)."""
    return grid.index_to_ras_points(entry_cells(grid, mask))


def nearest_entry_ras(grid, ras, mask: np.ndarray | None = None) -> tuple[np.ndarray, float] | None:
    """The entry-region voxel centre (or ``mask``'s) nearest an RAS point and its distance (mm); None
    without entries."""
    points = entry_points_ras(grid, mask)
    if not len(points):
        return None
    distances = np.linalg.norm(points - np.asarray(ras, float).reshape(1, 3), axis=1)
    index = int(np.argmin(distances))
    return points[index], float(distances[index])


def in_entry_region(grid, cell) -> bool:
    mask = grid.masks.get("entry")
    return bool(mask is not None and mask[tuple(cell)])


def target_point_ras(grid) -> np.ndarray | None:
    """The grid's own target point: the free target voxel nearest the target region's centroid (None
    when the grid has no target region)."""
    mask = grid.masks.get("target")
    if mask is None or not mask.any():
        return None
    cells = np.argwhere(mask)
    centroid = cells.mean(axis=0)
    return grid.index_to_ras_points(cells[int(np.argmin(np.linalg.norm(cells - centroid, axis=1)))])


def spread_points(points: np.ndarray, count: int, start: np.ndarray | None = None) -> np.ndarray:
    """Indices of ``count`` points in farthest-point order (the first nearest ``start``, else point 0)."""
    if not len(points):
        return np.zeros(0, int)
    first = int(np.argmin(np.linalg.norm(points - start, axis=1))) if start is not None else 0
    chosen = [first]
    distance = np.linalg.norm(points - points[first], axis=1)
    while len(chosen) < min(count, len(points)):
        index = int(np.argmax(distance))
        if distance[index] <= 0:
            break
        chosen.append(index)
        distance = np.minimum(distance, np.linalg.norm(points - points[index], axis=1))
    return np.asarray(chosen, int)


def region_summary(grid, count: int = SUMMARY_ENTRY_COUNT) -> dict:
    """What ``info`` prints: the target point and region, and the entry region's size, extent, rules
    and ``count`` spread-out entry points (RAS, mm) with their straight distance to the target."""
    target = target_point_ras(grid)
    target_mask = grid.masks.get("target")
    points = entry_points_ras(grid)
    summary: dict = {"target_ras": None if target is None else _rounded(target),
                     "target_voxels": int(target_mask.sum()) if target_mask is not None else 0,
                     "target_description": (grid.metadata.get("inputs") or {}).get("target"),
                     "entry_voxels": int(len(points))}
    if len(points):
        summary["entry_bounds_ras"] = [_rounded(points.min(axis=0)), _rounded(points.max(axis=0))]
        chosen = spread_points(points, count, start=target)
        summary["entry_examples"] = [
            {"entry_ras": _rounded(points[i]),
             **({"distance_to_target_mm": round(float(np.linalg.norm(points[i] - target)), 1)} if target is not None
                else {})} for i in chosen]
    rules = {"min_height_above_centroid_mm": grid.metadata.get("entry_min_height_mm")}
    if grid.metadata.get("entry_hemisphere"):
        rules["hemisphere"] = ((grid.metadata.get("anatomy") or {}).get("midline") or {}).get("target_side")
    if grid.metadata.get("entry_zone"):
        rules["zone"] = grid.metadata["entry_zone"]
    summary["entry_rules"] = rules
    return summary


def empty_zone_error(zone: dict, nearest: tuple[np.ndarray, float] | None) -> EmptyMaskError:
    centre = ", ".join(f"{v:.1f}" for v in zone["centre_ras"])
    hint = (f"; the nearest entry voxel is at RAS {', '.join(f'{v:.1f}' for v in nearest[0])}, "
            f"{nearest[1]:.1f} mm from its centre" if nearest is not None else "")
    return EmptyMaskError(f"the entry zone (RAS {centre}, radius {float(zone['radius_mm']):g} mm) holds no entry "
                          f"voxel (a free voxel on the brain's convexity, on the target's side){hint}")


def _rounded(point) -> list[float]:
    return [round(float(v), 2) for v in np.asarray(point, float).ravel()]
