"""A deterministic cohort of patients built from real template anatomy plus synthetic vessels.

No public angiography ships offline, so each patient combines:

* **brain**: the real MNI ICBM152 2009a T1 (shipped, see ``Resources/SampleData/LICENSE.md``) warped by
  a per-patient smooth deformation (global scale 0.9-1.1 per axis, a few degrees of rotation, a
  low-frequency displacement of up to ~3 mm), with a synthetic scalp and dark skull gap around it
  so that the T1 must really be thresholded and cleaned;
* **CST**: the real right CST streamlines of DIPY's sample bundle (shipped) and their mirror image
  for the left side, carried into the patient by the same deformation, written both as streamlines
  (``cst.tck``) and as a 2 mm label map (``cst.nii.gz``) as tractography would give;
* **vessels**: a branching tree (major trunks at the base, lenticulostriate perforators, deep veins,
  cortical branches that follow the brain surface and dip into sulci, radii ~0.5-2.5 mm), rendered
  into an oblique, anisotropic ToF-like volume with partial-volume blur, noise and isolated
  flow-artefact speckles;
* **targets**: deep structures (thalami, putamina, subthalamic nuclei) as a label volume with names;
* **reference CSF**: the template's lateral ventricles and other CSF, from its own grey- and
  white-matter maps (shipped), carried into the patient by the same deformation
  (``csf_reference.nii.gz``: 1 ventricles, 2 sulci and cisterns), and the reference midline, the
  template's plane R = 0 carried into the patient and fitted by a plane (``patient.json``). They are
  the truth the T1 segmentation and the plans are checked against, never an input of the grid.

Patient 1 is the undeformed template. Every patient comes from its id alone, at full resolution
(T1 1 mm, ToF 0.8x0.8x1.0 mm) or reduced for tests (T1 2 mm, ToF 1.6x1.6x2.0 mm).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import SimpleITK as sitk
from scipy import ndimage

from ..errors import PlannerInputError
from ..io_utils import write_json_atomic
from ..resources import sample_data_path
from .geometry import ImageGeometry, geometry_covering, rotation_matrix, sitk_from_array
from .rasterize import rasterize_tubes

# 2: reference CSF and midline. 3: the patients of 2 as its fixed random stream makes them; caches of
# 2 written before that fix hold other deformations under the same name, so they are left behind.
COHORT_VERSION = 3
DEFAULT_PATIENT_IDS = (1, 2, 3, 4, 5, 6, 7)
RESOLUTIONS = {
    # t1 spacing, ToF spacing, CST label spacing (mm)
    "full": {"t1": (1.0, 1.0, 1.0), "tof": (0.8, 0.8, 1.0), "cst": (2.0, 2.0, 2.0)},
    "reduced": {"t1": (2.0, 2.0, 2.0), "tof": (1.6, 1.6, 2.0), "cst": (2.5, 2.5, 2.5)},
}
TEMPLATE_T1 = "mni152_2009a_t1_1mm.nii.gz"
TEMPLATE_CST_RIGHT = "cst_right_sub1.tck"
TEMPLATE_CSF = "mni152_2009a_csf_1mm.nii.gz"
CSF_REFERENCE_LABELS = {"ventricles": 1, "sulci": 2}
TEMPLATE_BRAIN_LEVEL = 30.0          # template T1 value separating brain from background
TEMPLATE_CENTRE_RAS = np.array([0.0, -18.0, 12.0])

# Deep targets in template (MNI) coordinates: centre (mm) and radius (mm).
TARGET_STRUCTURES = {
    "thalamus_left": ((-12.0, -18.0, 8.0), 6.0),
    "thalamus_right": ((12.0, -18.0, 8.0), 6.0),
    "putamen_left": ((-25.0, 2.0, 2.0), 5.0),
    "putamen_right": ((25.0, 2.0, 2.0), 5.0),
    "stn_left": ((-12.0, -13.0, -5.0), 3.0),
    "stn_right": ((12.0, -13.0, -5.0), 3.0),
}
DEFAULT_TARGET = "thalamus_right"
VESSEL_BRIGHTNESS = 320.0


@dataclass(frozen=True)
class PatientFiles:
    """Paths of one generated patient."""

    patient_id: int
    directory: Path

    @property
    def t1(self) -> Path:
        return self.directory / "t1.nii.gz"

    @property
    def tof(self) -> Path:
        return self.directory / "tof.nii.gz"

    @property
    def cst_label(self) -> Path:
        return self.directory / "cst.nii.gz"

    @property
    def cst_streamlines(self) -> Path:
        return self.directory / "cst.tck"

    @property
    def targets(self) -> Path:
        return self.directory / "targets.nii.gz"

    @property
    def csf_reference(self) -> Path:
        return self.directory / "csf_reference.nii.gz"

    @property
    def structures(self) -> Path:
        return self.directory / "structures.json"

    @property
    def info(self) -> dict:
        return json.loads((self.directory / "patient.json").read_text(encoding="utf-8"))

    @property
    def default_target(self) -> str:
        return json.loads(self.structures.read_text(encoding="utf-8"))["default_target"]


# --------------------------------------------------------------------------------------------
# Template
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class _Template:
    t1: np.ndarray              # [i, j, k] float32, RAS-aligned 1 mm
    origin_ras: np.ndarray      # RAS of voxel (0, 0, 0)
    depth_mm: np.ndarray        # depth below the brain surface on a 2 mm grid (0 outside)
    depth_gradient: np.ndarray  # (3, ...) gradient of depth_mm (per mm), points inward
    depth_origin_ras: np.ndarray
    cst_right: tuple
    csf_labels: np.ndarray      # [i, j, k] uint8 on the T1's grid (CSF_REFERENCE_LABELS)


@lru_cache(maxsize=1)
def _template() -> _Template:
    image = sitk.ReadImage(str(sample_data_path(TEMPLATE_T1)))
    geometry = ImageGeometry.from_sitk(image)
    if not np.allclose(geometry.direction_ras, np.eye(3)) or not np.allclose(geometry.spacing_mm, 1.0):
        raise PlannerInputError("the shipped template must be RAS-aligned at 1 mm")
    t1 = np.ascontiguousarray(sitk.GetArrayFromImage(image).transpose(2, 1, 0)).astype(np.float32)
    brain = ndimage.binary_fill_holes(t1 > TEMPLATE_BRAIN_LEVEL)
    coarse = brain[::2, ::2, ::2]
    depth = ndimage.distance_transform_edt(coarse, sampling=2.0).astype(np.float32)
    gradient = np.stack(np.gradient(ndimage.gaussian_filter(depth, 1.0), 2.0)).astype(np.float32)
    import nibabel as nib
    streamlines = nib.streamlines.load(str(sample_data_path(TEMPLATE_CST_RIGHT))).streamlines
    csf = np.ascontiguousarray(sitk.GetArrayFromImage(sitk.ReadImage(str(sample_data_path(TEMPLATE_CSF))))
                               .transpose(2, 1, 0)).astype(np.uint8)
    if csf.shape != t1.shape:
        raise PlannerInputError("the shipped template CSF must share the template T1's grid")
    return _Template(t1=t1, origin_ras=geometry.origin_ras, depth_mm=depth, depth_gradient=gradient,
                     depth_origin_ras=geometry.origin_ras, cst_right=tuple(np.asarray(s, float) for s in streamlines),
                     csf_labels=csf)


def _sample(volume: np.ndarray, origin_ras: np.ndarray, spacing_mm: float, points_ras: np.ndarray,
            order: int = 1) -> np.ndarray:
    coordinates = ((points_ras - origin_ras) / spacing_mm).T
    return ndimage.map_coordinates(volume, coordinates, order=order, mode="constant", cval=0.0)


# --------------------------------------------------------------------------------------------
# Per-patient deformation (patient RAS -> template RAS) and its inverse
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Deformation:
    scale: np.ndarray        # patient size / template size, per axis
    rotation: np.ndarray     # 3x3
    translation: np.ndarray  # mm, patient centre - template centre
    wave_vectors: np.ndarray  # (M, 3) spatial frequencies (1/mm)
    wave_amplitudes: np.ndarray  # (M, 3) displacement directions x amplitude (mm)
    wave_phases: np.ndarray  # (M,)

    @classmethod
    def identity(cls) -> "Deformation":
        return cls(np.ones(3), np.eye(3), np.zeros(3), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0))

    @classmethod
    def random(cls, rng: np.random.Generator) -> "Deformation":
        scale = rng.uniform(0.9, 1.1, 3)
        rotation = (rotation_matrix("R", rng.uniform(-5, 5)) @ rotation_matrix("A", rng.uniform(-4, 4))
                    @ rotation_matrix("S", rng.uniform(-5, 5)))
        translation = rng.uniform(-4, 4, 3)
        count = 4
        directions = rng.normal(size=(count, 3))
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        wavelengths = rng.uniform(90, 160, count)
        wave_vectors = 2 * np.pi * directions / wavelengths[:, None]
        amplitudes = rng.normal(size=(count, 3))
        amplitudes *= (rng.uniform(1.0, 3.0, count) / np.linalg.norm(amplitudes, axis=1))[:, None]
        return cls(scale, rotation, translation, wave_vectors, amplitudes, rng.uniform(0, 2 * np.pi, count))

    def to_template(self, points_patient: np.ndarray) -> np.ndarray:
        """Patient RAS -> template RAS (what image resampling needs)."""
        local = (points_patient - TEMPLATE_CENTRE_RAS - self.translation) @ self.rotation / self.scale
        phase = local @ self.wave_vectors.T + self.wave_phases
        return TEMPLATE_CENTRE_RAS + local + np.sin(phase) @ self.wave_amplitudes

    def to_patient(self, points_template: np.ndarray, iterations: int = 8) -> np.ndarray:
        """Template RAS -> patient RAS, inverting :meth:`to_template` by fixed-point iteration."""
        points_template = np.asarray(points_template, dtype=float)
        linear = self.rotation * self.scale           # d(patient)/d(local)

        def affine_inverse(local: np.ndarray) -> np.ndarray:
            return TEMPLATE_CENTRE_RAS + self.translation + local @ linear.T

        estimate = affine_inverse(points_template - TEMPLATE_CENTRE_RAS)
        for _ in range(iterations):
            residual = points_template - self.to_template(estimate)
            estimate = estimate + residual @ linear.T
        return estimate

    def to_dict(self) -> dict:
        return {"scale": self.scale.tolist(), "rotation": self.rotation.tolist(),
                "translation_mm": self.translation.tolist(), "wave_vectors_per_mm": self.wave_vectors.tolist(),
                "wave_amplitudes_mm": self.wave_amplitudes.tolist(), "wave_phases": self.wave_phases.tolist()}


# --------------------------------------------------------------------------------------------
# Vessel tree (template space)
# --------------------------------------------------------------------------------------------
def _smooth_curve(waypoints: np.ndarray, radii: np.ndarray, step_mm: float = 1.0
                  ) -> tuple[np.ndarray, np.ndarray]:
    from scipy.interpolate import CubicSpline

    chord = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(waypoints, axis=0), axis=1))])
    samples = np.linspace(0, chord[-1], max(2, int(chord[-1] / step_mm)))
    curve = CubicSpline(chord, waypoints, bc_type="natural")(samples)
    return curve, np.interp(samples, chord, radii)


def _trunks(rng: np.random.Generator) -> list[tuple[np.ndarray, np.ndarray]]:
    """Major vessels: carotid/MCA, ACA arch, PCA, basilar, deep veins, perforators."""
    vessels = []

    def add(waypoints, radius_start, radius_end, jitter=2.0):
        points = np.asarray(waypoints, dtype=float)
        points = points + rng.normal(scale=jitter, size=points.shape) * np.r_[[0.0], np.ones(len(points) - 1)][:, None]
        vessels.append(_smooth_curve(points, np.linspace(radius_start, radius_end, len(points))))

    add([(0, -26, -46), (0, -22, -30), (0, -18, -18)], 1.8, 1.6, jitter=1.0)          # basilar
    for side in (-1.0, 1.0):
        add([(side * 14, 2, -24), (side * 22, 4, -14), (side * 36, 2, -6), (side * 46, -4, 4)], 2.5, 1.8)   # MCA
        add([(side * 4, 6, -14), (side * 3, 20, -4), (side * 3, 34, 14), (side * 3, 26, 40),
             (side * 3, 0, 58), (side * 3, -30, 60)], 1.8, 1.1)                        # ACA arch
        add([(side * 6, -16, -14), (side * 16, -30, -8), (side * 22, -50, -2), (side * 18, -74, 4)], 1.8, 1.2)  # PCA
        add([(side * 2, 2, 14), (side * 2, -14, 16), (side * 3, -30, 10)], 1.3, 1.3, jitter=1.0)   # int. cerebral vein
        add([(side * 14, 6, 16), (side * 8, 2, 15), (side * 3, 0, 14)], 0.8, 1.0, jitter=1.0)     # thalamostriate vein
        for _ in range(4):                                                              # lenticulostriate
            x0 = side * rng.uniform(16, 26)
            y0 = rng.uniform(-1, 6)
            add([(x0, y0, -14), (x0 + side * rng.uniform(-2, 4), y0 + rng.uniform(-3, 3), 0),
                 (x0 + side * rng.uniform(-3, 5), y0 + rng.uniform(-4, 4), rng.uniform(10, 22))], 0.7, 0.5, 1.0)
    return vessels


def _cortical_branch(rng: np.random.Generator, template: _Template, start: np.ndarray, direction: np.ndarray,
                     radius: float, length_mm: float, out: list, depth_target_mm: float = 3.0,
                     generation: int = 0) -> None:
    """A vessel that runs along the cortex at a few mm depth, spawning children and sulcal dips."""
    step = 1.5
    points, radii = [start.copy()], [radius]
    position, heading = start.astype(float).copy(), direction / np.linalg.norm(direction)
    steps = int(length_mm / step)
    for index in range(steps):
        depth = float(_sample(template.depth_mm, template.depth_origin_ras, 2.0, position[None])[0])
        gradient = np.array([_sample(template.depth_gradient[a], template.depth_origin_ras, 2.0, position[None])[0]
                             for a in range(3)])
        norm = np.linalg.norm(gradient)
        normal = gradient / norm if norm > 1e-6 else np.zeros(3)
        heading = 0.85 * heading + 0.3 * rng.normal(size=3)
        heading -= 0.8 * np.dot(heading, normal) * normal          # stay tangent to the surface
        heading -= 0.25 * np.clip(depth - depth_target_mm, -3, 3) * normal  # hold the depth
        heading /= np.linalg.norm(heading) + 1e-9
        position = position + step * heading
        if depth <= 0 and index > 2:
            break
        current_radius = radius * (1.0 - 0.4 * index / max(steps, 1))
        points.append(position.copy())
        radii.append(max(current_radius, 0.5))
        if generation < 2 and current_radius * 0.7 >= 0.5 and rng.random() < 0.05:
            side_heading = np.cross(heading, normal) * rng.choice([-1, 1]) + 0.5 * heading
            _cortical_branch(rng, template, position, side_heading, current_radius * 0.7,
                             length_mm * rng.uniform(0.3, 0.6), out, depth_target_mm, generation + 1)
        if rng.random() < 0.03 and norm > 1e-6:
            dip_length = rng.uniform(8, 20)
            dip = position + normal[None, :] * np.linspace(0, dip_length, int(dip_length) + 1)[:, None]
            out.append((dip, np.full(len(dip), 0.5)))
    if len(points) >= 2:
        out.append((np.asarray(points), np.asarray(radii)))


def vessel_tree_template(rng: np.random.Generator) -> list[tuple[np.ndarray, np.ndarray]]:
    """Centrelines (mm, template RAS) and radii (mm) of one patient's vessel tree."""
    template = _template()
    vessels = _trunks(rng)
    trunk_count = len(vessels)
    for points, radii in vessels[1:trunk_count]:
        if radii[0] < 1.1:       # perforators and small veins do not feed cortical branches
            continue
        for _ in range(3):
            index = int(rng.integers(len(points) // 2, len(points)))
            heading = rng.normal(size=3)
            _cortical_branch(rng, template, points[index], heading, min(1.3, float(radii[index])),
                             rng.uniform(40, 90), vessels)
    return vessels


# --------------------------------------------------------------------------------------------
# Patient generation
# --------------------------------------------------------------------------------------------
# The random stream of version 1's patients: later versions add files (the reference CSF and
# midline) to the same patients, on which the shipped models were trained and evaluated.
_RANDOM_STREAM = 1


def _patient_rng(patient_id: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([_RANDOM_STREAM, 20200, int(patient_id)]))


def _write_image(array_ijk: np.ndarray, geometry: ImageGeometry, path: Path) -> None:
    sitk.WriteImage(sitk_from_array(array_ijk, geometry), str(path), useCompression=True)


def generate_patient(patient_id: int, out_dir: str | os.PathLike, resolution: str = "full") -> PatientFiles:
    """Generate one patient's images into ``out_dir`` (created atomically: all files or none)."""
    if resolution not in RESOLUTIONS:
        raise PlannerInputError(f"resolution must be one of {sorted(RESOLUTIONS)}, got {resolution!r}")
    if int(patient_id) < 1:
        raise PlannerInputError(f"patient ids start at 1, got {patient_id}")
    out_dir = Path(out_dir)
    spacings = RESOLUTIONS[resolution]
    rng = _patient_rng(patient_id)
    template = _template()
    deformation = Deformation.identity() if patient_id == 1 else Deformation.random(rng)

    # Head box in patient space: the template brain box mapped through the deformation, plus scalp.
    brain_ijk = np.argwhere(template.t1[::4, ::4, ::4] > TEMPLATE_BRAIN_LEVEL) * 4
    brain_patient = deformation.to_patient(brain_ijk + template.origin_ras)
    head_lo, head_hi = brain_patient.min(axis=0) - 14.0, brain_patient.max(axis=0) + 14.0

    t1_rotation = np.eye(3) if patient_id == 1 else rotation_matrix("S", rng.uniform(-3, 3))
    t1_geometry = geometry_covering(head_lo, head_hi, spacings["t1"], t1_rotation)
    tof_rotation = rotation_matrix("R", rng.uniform(6, 12)) @ rotation_matrix("S", rng.uniform(-4, 4))
    tof_geometry = geometry_covering(head_lo + 6.0, head_hi - 6.0, spacings["tof"], tof_rotation)
    cst_geometry = geometry_covering(head_lo + 0.7, head_hi, spacings["cst"])

    def template_values_at(geometry: ImageGeometry) -> np.ndarray:
        """Template T1 pulled back to a patient grid, plus the depth outside the brain (mm)."""
        ijk = np.indices(geometry.shape, dtype=np.float32).reshape(3, -1).T
        points = deformation.to_template(geometry.ijk_to_ras_points(ijk))
        values = _sample(template.t1, template.origin_ras, 1.0, points).reshape(geometry.shape)
        return values

    # T1: warped template, dark CSF/skull gap, bright scalp, noise.
    t1_values = template_values_at(t1_geometry)
    brain = ndimage.binary_fill_holes(t1_values > TEMPLATE_BRAIN_LEVEL)
    outside_mm = ndimage.distance_transform_edt(~brain, sampling=t1_geometry.spacing_mm)
    scalp = (outside_mm > 6.0) & (outside_mm <= 11.0)
    gain = rng.uniform(0.9, 1.1)
    t1 = gain * t1_values + np.where(scalp, 170.0, 0.0) + np.where((outside_mm > 0) & (outside_mm <= 6.0), 12.0, 0.0)
    t1 += rng.normal(scale=4.0, size=t1.shape)
    t1_array = np.clip(np.round(t1), 0, 32000).astype(np.int16)

    # Vessels: template-space tree carried into the patient, rendered into the ToF grid.
    vessels_template = vessel_tree_template(rng)
    vessel_lines = [deformation.to_patient(points) for points, _ in vessels_template]
    vessel_radii = [radii * float(np.cbrt(np.prod(deformation.scale))) for _, radii in vessels_template]
    vessel_mask = rasterize_tubes(vessel_lines, vessel_radii, tof_geometry)
    head_on_tof = _resample_nearest(brain | (outside_mm <= 11.0), t1_geometry, tof_geometry)
    tof = np.where(head_on_tof, rng.normal(80.0, 6.0, tof_geometry.shape), rng.normal(4.0, 2.0, tof_geometry.shape))
    tof += VESSEL_BRIGHTNESS * ndimage.gaussian_filter(vessel_mask.astype(np.float32), 0.5)
    speckles = rng.integers(0, np.asarray(tof_geometry.shape), size=(60, 3))
    speckles = speckles[head_on_tof[tuple(speckles.T)]]
    tof[tuple(speckles.T)] = 420.0                               # single-voxel flow artefacts
    tof_array = np.clip(np.round(tof), 0, 32000).astype(np.int16)

    # CST: real right bundle and its mirror image, into the patient.
    cst_template = list(template.cst_right) + [s * np.array([-1.0, 1.0, 1.0]) for s in template.cst_right]
    cst_patient = [deformation.to_patient(s) for s in cst_template]
    cst_mask = rasterize_tubes(cst_patient, 2.0, cst_geometry)

    # Reference CSF (nearest label) and midline: the truth, pulled back through the deformation.
    ijk = np.indices(t1_geometry.shape, dtype=np.float32).reshape(3, -1).T
    template_points = deformation.to_template(t1_geometry.ijk_to_ras_points(ijk))
    csf_reference = _sample(template.csf_labels.astype(np.float32), template.origin_ras, 1.0, template_points,
                            order=0).reshape(t1_geometry.shape).astype(np.uint8)
    a_grid, s_grid = np.meshgrid(np.linspace(-70, 40, 23), np.linspace(-20, 70, 19))
    midline_points = deformation.to_patient(np.stack([np.zeros(a_grid.size), a_grid.ravel(), s_grid.ravel()], 1))
    from .midline import plane_through_points
    midline_reference = plane_through_points(midline_points)

    # Targets.
    targets = np.zeros(t1_geometry.shape, dtype=np.uint8)
    structures = {}
    for value, (name, (centre_template, radius)) in enumerate(TARGET_STRUCTURES.items(), start=1):
        centre = deformation.to_patient(np.asarray(centre_template, dtype=float)[None])[0]
        radius_patient = radius * float(np.cbrt(np.prod(deformation.scale)))
        sphere = rasterize_tubes([centre[None]], [np.array([radius_patient])], t1_geometry)
        targets[sphere & (targets == 0)] = value
        structures[name] = {"label_file": "targets.nii.gz", "label_value": value,
                            "centre_ras": [float(c) for c in centre], "radius_mm": radius_patient}

    out_dir.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}-", dir=out_dir.parent))
    try:
        _write_image(t1_array, t1_geometry, staging / "t1.nii.gz")
        _write_image(tof_array, tof_geometry, staging / "tof.nii.gz")
        _write_image(cst_mask.astype(np.uint8), cst_geometry, staging / "cst.nii.gz")
        _write_image(targets, t1_geometry, staging / "targets.nii.gz")
        _write_image(csf_reference, t1_geometry, staging / "csf_reference.nii.gz")
        import nibabel as nib
        nib.streamlines.save(nib.streamlines.Tractogram(cst_patient, affine_to_rasmm=np.eye(4)),
                             str(staging / "cst.tck"))
        write_json_atomic(staging / "structures.json", {"structures": structures, "default_target": DEFAULT_TARGET})
        write_json_atomic(staging / "patient.json", {
            "patient_id": int(patient_id), "cohort_version": COHORT_VERSION, "resolution": resolution,
            "deformation": deformation.to_dict(),
            "geometries": {"t1": t1_geometry.to_dict(), "tof": tof_geometry.to_dict(), "cst": cst_geometry.to_dict()},
            "vessel_count": len(vessel_lines),
            "vessel_length_mm": float(sum(np.linalg.norm(np.diff(v, axis=0), axis=1).sum() for v in vessel_lines)),
            "tof_vessel_brightness": VESSEL_BRIGHTNESS,
            "csf_reference_labels": CSF_REFERENCE_LABELS,
            "midline_reference": midline_reference.to_dict(),
            "sources": {"t1": "MNI ICBM152 2009a symmetric T1 (see Resources/SampleData/LICENSE.md)",
                        "cst": "DIPY minimal_bundles sub_1 CST_R and its mirror (see Resources/SampleData/LICENSE.md)",
                        "vessels": "synthetic"},
        })
        if out_dir.exists():
            shutil.rmtree(out_dir)
        os.replace(staging, out_dir)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return PatientFiles(patient_id=int(patient_id), directory=out_dir)


def _resample_nearest(mask: np.ndarray, source: ImageGeometry, target: ImageGeometry) -> np.ndarray:
    from .segmentation import resample_mask
    return resample_mask(mask, source, target, mode="majority")


def cache_root() -> Path:
    override = os.environ.get("CATHETER_RL_PLANNER_CACHE")
    return Path(override) if override else Path.home() / ".cache" / "catheter-rl-planner"


def patient_dir(patient_id: int, resolution: str = "full", root: str | os.PathLike | None = None) -> Path:
    root = Path(root) if root is not None else cache_root()
    return root / f"cohort-v{COHORT_VERSION}-{resolution}" / f"patient_{int(patient_id):02d}"


def get_patient(patient_id: int, resolution: str = "full", root: str | os.PathLike | None = None) -> PatientFiles:
    """A default-cohort patient, generated on first use and cached."""
    directory = patient_dir(patient_id, resolution, root)
    if (directory / "patient.json").exists():
        return PatientFiles(patient_id=int(patient_id), directory=directory)
    return generate_patient(patient_id, directory, resolution)


def default_cohort(resolution: str = "full", root: str | os.PathLike | None = None,
                   patient_ids: tuple[int, ...] = DEFAULT_PATIENT_IDS) -> list[PatientFiles]:
    return [get_patient(pid, resolution, root) for pid in patient_ids]


def get_grid(patient_id: int, resolution: str = "full", spacing_mm: float = 1.0, extent_mm: float = 256.0,
             catheter_diameter_mm: float = 2.5, root: str | os.PathLike | None = None, nogo_anatomy: bool = True):
    """A cohort patient's occupancy grid (default target, CST streamlines), built once and cached.

    ``nogo_anatomy=False`` builds it from vessels, CST and the brain boundary alone, without margins
    (for ablations and for tests of pairs found on such grids)."""
    from .grid import GRID_FORMAT_VERSION
    from .build import GridConfig, TargetSpec, build_grid
    from .grid_io import load_grid, save_grid

    patient = get_patient(patient_id, resolution, root)
    key = (f"v{GRID_FORMAT_VERSION}_s{spacing_mm:g}_e{extent_mm:g}_d{catheter_diameter_mm:g}"
           + ("" if nogo_anatomy else "_plain"))
    directory = patient.directory / "grids" / key
    if (directory / "grid.json").exists():
        return load_grid(directory)
    plain = {} if nogo_anatomy else {"ventricles": False, "sulci": False, "midline": False, "margin_mm": 0.0}
    config = GridConfig(spacing_mm=spacing_mm, extent_mm=extent_mm, catheter_diameter_mm=catheter_diameter_mm, **plain)
    grid = build_grid(patient.t1, patient.tof, str(patient.cst_streamlines), TargetSpec(name=patient.default_target),
                      config, structures_file=patient.structures)
    directory.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{key}-", dir=directory.parent))
    try:
        save_grid(grid, staging)
        if not directory.exists():
            os.replace(staging, directory)
        else:
            shutil.rmtree(staging)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return load_grid(directory)


def map2d_through_target(grid):
    """The coronal 2D map through the centre of the target region (the central slice if none)."""
    target = grid.masks.get("target")
    index = int(np.round(np.argwhere(target)[:, 1].mean())) if target is not None and target.any() else None
    return grid.slice2d("coronal", index=index)
