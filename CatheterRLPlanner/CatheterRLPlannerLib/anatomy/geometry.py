"""Voxel grids in physical space.

Conventions used across the library:

* Arrays are indexed ``[i, j, k]`` (Slicer's IJK), never SimpleITK's ``[k, j, i]``.
* Physical coordinates are RAS millimetres (Slicer's world frame). Files written for ITK/NRRD are
  LPS, as those formats require; the conversion is one diagonal matrix, :data:`LPS_TO_RAS`.
* ``ijk_to_ras`` is a 4x4 homogeneous matrix whose columns are the voxel axes scaled by the spacing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import SimpleITK as sitk

LPS_TO_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])


@dataclass(frozen=True, eq=False)
class ImageGeometry:
    """Shape and IJK->RAS matrix of a 3D voxel grid."""

    shape: tuple[int, int, int]
    ijk_to_ras: np.ndarray

    def __post_init__(self) -> None:
        matrix = np.asarray(self.ijk_to_ras, dtype=float)
        if matrix.shape != (4, 4):
            raise ValueError(f"ijk_to_ras must be 4x4, got {matrix.shape}")
        object.__setattr__(self, "ijk_to_ras", matrix)
        object.__setattr__(self, "shape", tuple(int(n) for n in self.shape))

    # --- derived matrices -------------------------------------------------------------------
    @property
    def ijk_to_lps(self) -> np.ndarray:
        return LPS_TO_RAS @ self.ijk_to_ras

    @property
    def ras_to_ijk(self) -> np.ndarray:
        return np.linalg.inv(self.ijk_to_ras)

    @property
    def spacing_mm(self) -> np.ndarray:
        return np.linalg.norm(self.ijk_to_ras[:3, :3], axis=0)

    @property
    def direction_ras(self) -> np.ndarray:
        """Unit voxel-axis directions as columns (RAS)."""
        return self.ijk_to_ras[:3, :3] / self.spacing_mm

    @property
    def origin_ras(self) -> np.ndarray:
        return self.ijk_to_ras[:3, 3].copy()

    @property
    def voxel_volume_mm3(self) -> float:
        return float(abs(np.linalg.det(self.ijk_to_ras[:3, :3])))

    # --- point mapping ----------------------------------------------------------------------
    def ijk_to_ras_points(self, ijk: np.ndarray) -> np.ndarray:
        ijk = np.asarray(ijk, dtype=float)
        return ijk @ self.ijk_to_ras[:3, :3].T + self.ijk_to_ras[:3, 3]

    def ras_to_ijk_points(self, ras: np.ndarray) -> np.ndarray:
        """Continuous voxel coordinates of RAS points (voxel centres are at integers)."""
        ras = np.asarray(ras, dtype=float)
        inverse = self.ras_to_ijk
        return ras @ inverse[:3, :3].T + inverse[:3, 3]

    def contains_ijk(self, ijk: np.ndarray) -> np.ndarray:
        """True where a continuous index lies inside the grid (within half a voxel of a centre)."""
        ijk = np.atleast_2d(ijk)
        upper = np.asarray(self.shape, dtype=float) - 0.5
        return np.all((ijk >= -0.5) & (ijk < upper), axis=-1)

    def corners_ras(self) -> np.ndarray:
        """The 8 corners of the grid's physical box (voxel edges, not centres)."""
        lo = np.full(3, -0.5)
        hi = np.asarray(self.shape, dtype=float) - 0.5
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        return self.ijk_to_ras_points(corners)

    def bounds_ras(self) -> tuple[np.ndarray, np.ndarray]:
        corners = self.corners_ras()
        return corners.min(axis=0), corners.max(axis=0)

    def is_oblique(self, tolerance: float = 1e-6) -> bool:
        direction = np.abs(self.direction_ras)
        return bool(np.any((direction > tolerance) & (direction < 1 - tolerance)))

    # --- constructors -----------------------------------------------------------------------
    @classmethod
    def from_sitk(cls, image: sitk.Image) -> "ImageGeometry":
        if image.GetDimension() != 3:
            raise ValueError("only 3D images carry an ImageGeometry")
        direction_lps = np.asarray(image.GetDirection(), dtype=float).reshape(3, 3)
        spacing = np.asarray(image.GetSpacing(), dtype=float)
        ijk_to_lps = np.eye(4)
        ijk_to_lps[:3, :3] = direction_lps * spacing
        ijk_to_lps[:3, 3] = image.GetOrigin()
        return cls(shape=tuple(image.GetSize()), ijk_to_ras=LPS_TO_RAS @ ijk_to_lps)

    @classmethod
    def centred_cube(cls, centre_ras: np.ndarray, extent_mm: float | tuple, spacing_mm: float | tuple
                     ) -> "ImageGeometry":
        """An RAS-aligned grid (i→R, j→A, k→S) whose box is centred on ``centre_ras``."""
        extent = np.broadcast_to(np.asarray(extent_mm, dtype=float), (3,))
        spacing = np.broadcast_to(np.asarray(spacing_mm, dtype=float), (3,))
        if np.any(spacing <= 0) or np.any(extent <= 0):
            raise ValueError("spacing and extent must be positive")
        shape = np.maximum(1, np.round(extent / spacing)).astype(int)
        matrix = np.diag(np.append(spacing, 1.0))
        matrix[:3, 3] = np.asarray(centre_ras, dtype=float) - spacing * (shape - 1) / 2.0
        return cls(shape=tuple(shape), ijk_to_ras=matrix)

    def sub_grid(self, lo_ijk, hi_ijk) -> "ImageGeometry":
        """The voxels ``lo_ijk`` to ``hi_ijk`` (inclusive) of this grid, as a grid of their own."""
        lo = np.asarray(lo_ijk, dtype=int)
        shape = np.asarray(hi_ijk, dtype=int) - lo + 1
        matrix = self.ijk_to_ras.copy()
        matrix[:3, 3] = self.ijk_to_ras_points(lo)
        return ImageGeometry(shape=tuple(int(n) for n in shape), ijk_to_ras=matrix)

    def to_sitk_reference(self, pixel_type: int = sitk.sitkUInt8) -> sitk.Image:
        """An empty SimpleITK image with this geometry (for ``sitk.Resample``)."""
        image = sitk.Image([int(n) for n in self.shape], pixel_type)
        self.apply_to_sitk(image)
        return image

    def apply_to_sitk(self, image: sitk.Image) -> None:
        ijk_to_lps = self.ijk_to_lps
        spacing = np.linalg.norm(ijk_to_lps[:3, :3], axis=0)
        image.SetSpacing([float(s) for s in spacing])
        image.SetOrigin([float(v) for v in ijk_to_lps[:3, 3]])
        image.SetDirection([float(v) for v in (ijk_to_lps[:3, :3] / spacing).ravel()])

    def to_dict(self) -> dict:
        return {"shape": list(self.shape), "ijk_to_ras": self.ijk_to_ras.tolist()}

    @classmethod
    def from_dict(cls, payload: dict) -> "ImageGeometry":
        return cls(shape=tuple(payload["shape"]), ijk_to_ras=np.asarray(payload["ijk_to_ras"]))


def array_from_sitk(image: sitk.Image) -> np.ndarray:
    """Voxel array indexed [i, j, k]."""
    return np.ascontiguousarray(sitk.GetArrayViewFromImage(image).transpose(2, 1, 0))


def sitk_from_array(array_ijk: np.ndarray, geometry: ImageGeometry) -> sitk.Image:
    if tuple(array_ijk.shape) != tuple(geometry.shape):
        raise ValueError(f"array shape {array_ijk.shape} does not match geometry {geometry.shape}")
    if array_ijk.dtype == bool:
        array_ijk = array_ijk.astype(np.uint8)
    image = sitk.GetImageFromArray(np.ascontiguousarray(array_ijk.transpose(2, 1, 0)))
    geometry.apply_to_sitk(image)
    return image


def rotation_matrix(axis: str, degrees: float) -> np.ndarray:
    """3x3 rotation about the R, A or S axis, for building oblique test and sample geometries."""
    angle = np.deg2rad(degrees)
    c, s = np.cos(angle), np.sin(angle)
    index = "RAS".index(axis)
    others = [a for a in range(3) if a != index]
    rotation = np.eye(3)
    rotation[others[0], others[0]] = c
    rotation[others[0], others[1]] = -s
    rotation[others[1], others[0]] = s
    rotation[others[1], others[1]] = c
    return rotation


def geometry_covering(bounds_min_ras: np.ndarray, bounds_max_ras: np.ndarray, spacing_mm: tuple,
                      rotation: np.ndarray | None = None) -> ImageGeometry:
    """A grid with the given spacing and axis rotation whose voxels cover an RAS box."""
    rotation = np.eye(3) if rotation is None else np.asarray(rotation, dtype=float)
    spacing = np.asarray(spacing_mm, dtype=float)
    lo, hi = np.asarray(bounds_min_ras, dtype=float), np.asarray(bounds_max_ras, dtype=float)
    box_corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    # Express the box corners in the rotated frame and take their extent along each rotated axis.
    local = box_corners @ rotation
    local_lo, local_hi = local.min(axis=0), local.max(axis=0)
    shape = np.ceil((local_hi - local_lo) / spacing).astype(int) + 1
    matrix = np.eye(4)
    matrix[:3, :3] = rotation * spacing
    matrix[:3, 3] = rotation @ local_lo
    return ImageGeometry(shape=tuple(shape), ijk_to_ras=matrix)
