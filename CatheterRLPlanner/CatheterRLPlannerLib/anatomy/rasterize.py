"""Rasterise polylines (vessel centrelines, tractography streamlines) as tubes on a voxel grid."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from .geometry import ImageGeometry

# Points per chunk when testing candidate voxels against tube samples; bounds peak memory.
_CHUNK_POINTS = 4096


def resample_polyline(points_ras: np.ndarray, radii_mm: np.ndarray, step_mm: float
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Points every ``step_mm`` along a polyline, with radii interpolated along it."""
    points_ras = np.asarray(points_ras, dtype=float)
    radii_mm = np.broadcast_to(np.asarray(radii_mm, dtype=float), (len(points_ras),))
    if len(points_ras) == 1:
        return points_ras.copy(), radii_mm.copy()
    segment_lengths = np.linalg.norm(np.diff(points_ras, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(segment_lengths)])
    count = max(2, int(np.ceil(arc[-1] / step_mm)) + 1)
    samples = np.linspace(0.0, arc[-1], count)
    resampled = np.stack([np.interp(samples, arc, points_ras[:, axis]) for axis in range(3)], axis=1)
    return resampled, np.interp(samples, arc, radii_mm)


def rasterize_tubes(polylines_ras: Sequence[np.ndarray], radii_mm: Sequence[np.ndarray] | float,
                    geometry: ImageGeometry) -> np.ndarray:
    """Boolean [i, j, k] mask of the voxels whose centres lie within a tube around any polyline.

    Each tube is the union of balls centred on points sampled at most half the smallest voxel
    spacing apart, so the sweep leaves no gaps between samples. Distances are measured in mm with
    the grid's real (possibly oblique, anisotropic) geometry.
    """
    mask = np.zeros(geometry.shape, dtype=bool)
    if isinstance(radii_mm, (int, float)):
        radii_mm = [np.full(len(p), float(radii_mm)) for p in polylines_ras]
    step_mm = 0.5 * float(geometry.spacing_mm.min())
    all_points, all_radii = [], []
    for points, radii in zip(polylines_ras, radii_mm):
        if len(points) == 0:
            continue
        sampled, sampled_radii = resample_polyline(points, radii, step_mm)
        all_points.append(sampled)
        all_radii.append(sampled_radii)
    if not all_points:
        return mask
    points_ras = np.concatenate(all_points)
    radii = np.concatenate(all_radii)
    points_ijk = geometry.ras_to_ijk_points(points_ras)
    matrix = geometry.ijk_to_ras[:3, :3]
    spacing = geometry.spacing_mm
    shape = np.asarray(geometry.shape)

    # Group samples by the voxel half-width their ball needs, so each group shares one offset box.
    half_widths = np.ceil(radii[:, None] / spacing[None, :]).astype(int).max(axis=1) + 1
    for half_width in np.unique(half_widths):
        selected = half_widths == half_width
        span = np.arange(-half_width, half_width + 1)
        offsets = np.stack(np.meshgrid(span, span, span, indexing="ij"), axis=-1).reshape(-1, 3)
        group_ijk, group_radii = points_ijk[selected], radii[selected]
        for start in range(0, len(group_ijk), _CHUNK_POINTS):
            centres = group_ijk[start:start + _CHUNK_POINTS]
            chunk_radii = group_radii[start:start + _CHUNK_POINTS]
            base = np.round(centres).astype(int)
            candidates = base[:, None, :] + offsets[None, :, :]            # (P, O, 3) voxel indices
            delta_mm = (candidates - centres[:, None, :]) @ matrix.T          # (P, O, 3) in mm
            inside = np.einsum("pox,pox->po", delta_mm, delta_mm) <= chunk_radii[:, None] ** 2
            inside &= np.all((candidates >= 0) & (candidates < shape), axis=-1)
            hits = candidates[inside]
            mask[hits[:, 0], hits[:, 1], hits[:, 2]] = True
    return mask
