"""The mid-sagittal plane of a brain: where a path would cross from one hemisphere to the other.

The plane is found as the brain mask's plane of best mirror symmetry (:func:`midsagittal_plane`).
The planner treats a slab around the plane as a no-go structure (the falx and the interhemispheric
fissure), so that no path crosses the midline unless the user allows it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import ImageGeometry, rotation_matrix

# The mask is compared with its mirror image on a grid this coarse (mm).
_COARSE_MM = 2.0
_MAX_POINTS = 10000


@dataclass(frozen=True)
class MidlinePlane:
    """A plane in RAS: the points x with ``normal_ras . x == offset_mm`` (``normal_ras`` unit, towards R)."""

    normal_ras: tuple[float, float, float]
    offset_mm: float
    asymmetry_mm: float = float("nan")   # mean distance of the mirrored brain surface to the surface

    def signed_distance_mm(self, points_ras: np.ndarray) -> np.ndarray:
        """Signed distance of RAS points to the plane (positive on the right)."""
        return np.asarray(points_ras, float) @ np.asarray(self.normal_ras) - self.offset_mm

    def to_dict(self) -> dict:
        return {"normal_ras": [round(float(v), 6) for v in self.normal_ras],
                "offset_mm": round(float(self.offset_mm), 4),
                "asymmetry_mm": round(float(self.asymmetry_mm), 4)}

    @classmethod
    def from_dict(cls, data: dict) -> "MidlinePlane":
        return cls(tuple(float(v) for v in data["normal_ras"]), float(data["offset_mm"]),
                   float(data.get("asymmetry_mm", float("nan"))))


def _normal(tilt_a_deg: float, tilt_s_deg: float) -> np.ndarray:
    return rotation_matrix("S", tilt_s_deg) @ rotation_matrix("A", tilt_a_deg) @ np.array([1.0, 0.0, 0.0])


def midsagittal_plane(mask: np.ndarray, geometry: ImageGeometry, intensity: np.ndarray | None = None) -> MidlinePlane:
    """The plane of best mirror symmetry of a brain mask (see the module docstring).

    The brain's outer surface is mirrored in a candidate plane and scored by the mean distance of
    the mirrored surface points to the surface (a smooth chamfer score, read from the surface's
    distance map); Nelder-Mead minimises it over two tilts and a shift, from the plane through the
    centroid normal to R.
    """
    from scipy import ndimage, optimize

    step = max(1, int(round(_COARSE_MM / float(np.min(geometry.spacing_mm)))))
    coarse = mask[::step, ::step, ::step]
    spacing = geometry.spacing_mm * step
    surface = coarse & ~ndimage.binary_erosion(coarse, border_value=0)
    cells = np.argwhere(surface)
    if len(cells) > _MAX_POINTS:
        cells = cells[np.random.default_rng(0).choice(len(cells), _MAX_POINTS, replace=False)]
    to_ras = geometry.ijk_to_ras.copy()
    to_ras[:3, :3] = to_ras[:3, :3] * step
    points = cells @ to_ras[:3, :3].T + to_ras[:3, 3]
    from_ras = np.linalg.inv(to_ras)
    distance = ndimage.distance_transform_edt(~surface, sampling=spacing).astype(np.float32)
    if intensity is not None:
        # Inside points scored by the T1's mirror difference: the fissure, ventricles and deep
        # nuclei fix the plane where the outline alone is bent by the head's asymmetry.
        inner = np.argwhere(coarse & ndimage.binary_erosion(coarse, iterations=2))
        if len(inner) > _MAX_POINTS:
            inner = inner[np.random.default_rng(1).choice(len(inner), _MAX_POINTS, replace=False)]
        values = np.asarray(intensity[::step, ::step, ::step], np.float32)
        scale = float(np.std(values[coarse])) or 1.0
        values = values / scale
        inner_points = inner @ to_ras[:3, :3].T + to_ras[:3, 3]
        inner_values = values[tuple(inner.T)]
    centroid = (np.argwhere(coarse).mean(axis=0)) @ to_ras[:3, :3].T + to_ras[:3, 3]

    def plane(params) -> tuple[np.ndarray, float]:
        normal = _normal(params[0], params[1])
        return normal, float(centroid @ normal + params[2])

    def score(params) -> float:
        normal, offset = plane(params)
        mirrored = points - 2.0 * (points @ normal - offset)[:, None] * normal
        ijk = mirrored @ from_ras[:3, :3].T + from_ras[:3, 3]
        outline = float(ndimage.map_coordinates(distance, ijk.T, order=1, mode="nearest").mean())
        if intensity is None:
            return outline
        mirrored = inner_points - 2.0 * (inner_points @ normal - offset)[:, None] * normal
        ijk = mirrored @ from_ras[:3, :3].T + from_ras[:3, 3]
        other = ndimage.map_coordinates(values, ijk.T, order=1, mode="nearest")
        return float(np.mean((other - inner_values) ** 2))

    best = optimize.minimize(score, np.zeros(3), method="Nelder-Mead",
                             options={"initial_simplex": np.array([[0, 0, 0], [6, 0, 0], [0, 6, 0], [0, 0, 6.0]]),
                                      "xatol": 0.05, "fatol": 1e-4, "maxiter": 400})
    normal, offset = plane(best.x)
    return MidlinePlane(tuple(float(v) for v in normal), offset, float(best.fun))


def plane_through_points(points_ras: np.ndarray) -> MidlinePlane:
    """The least-squares plane of points (its normal turned towards R)."""
    points = np.asarray(points_ras, float)
    centre = points.mean(axis=0)
    normal = np.linalg.svd(points - centre)[2][-1]
    if normal[0] < 0:
        normal = -normal
    return MidlinePlane(tuple(float(v) for v in normal), float(centre @ normal))
