"""Thresholds, connected components and island removal."""

import numpy as np
import pytest
import SimpleITK as sitk

from CatheterRLPlannerLib.anatomy.geometry import ImageGeometry, sitk_from_array
from CatheterRLPlannerLib.anatomy.segmentation import (ThresholdResult, brain_mask_from_t1, distance_to_mask_mm,
                                                       largest_component, otsu_threshold, remove_small_islands,
                                                       robust_vessel_threshold, vessel_mask_from_tof)
from CatheterRLPlannerLib.errors import EmptyMaskError
from scipy import ndimage


def test_otsu_separates_two_modes():
    rng = np.random.default_rng(1)
    values = np.concatenate([rng.normal(20, 3, 5000), rng.normal(120, 5, 3000)])
    threshold = otsu_threshold(values)
    assert 40 < threshold < 100


def test_robust_vessel_threshold_ignores_bright_minority():
    rng = np.random.default_rng(2)
    background = rng.normal(80, 5, 100000)
    vessels = rng.normal(350, 20, 3000)
    threshold = robust_vessel_threshold(np.concatenate([background, vessels]))
    assert 105 < threshold < 125          # ~80 + 6 x 5, barely moved by 3 % bright voxels
    assert (background > threshold).sum() == 0
    assert (vessels > threshold).all()


def test_largest_component_and_islands():
    mask = np.zeros((20, 20, 20), bool)
    mask[2:8, 2:8, 2:8] = True            # 216 voxels
    mask[12:14, 12:14, 12:14] = True      # 8 voxels
    mask[17, 17, 17] = True               # 1 voxel
    big = largest_component(mask)
    assert big.sum() == 216 and not big[17, 17, 17]
    cleaned = remove_small_islands(mask, 5)
    assert cleaned.sum() == 224 and not cleaned[17, 17, 17]


def test_brain_mask_largest_component_fills_holes_and_drops_scalp():
    geometry = ImageGeometry.centred_cube(np.zeros(3), 60.0, 1.0)
    ras = np.indices(geometry.shape).reshape(3, -1).T
    radius = np.linalg.norm(geometry.ijk_to_ras_points(ras), axis=1).reshape(geometry.shape)
    t1 = np.where(radius <= 18, 150.0, 0.0)
    t1[radius <= 5] = 10.0                                     # a dark 'ventricle' inside
    t1[(radius > 23) & (radius <= 26)] = 150.0                 # scalp shell beyond a gap
    result = brain_mask_from_t1(sitk_from_array(t1.astype(np.float32), geometry))
    np.testing.assert_array_equal(result.mask, radius <= 18)
    assert result.automatic and 10 < result.threshold < 150


def test_brain_threshold_that_leaves_nothing_is_an_error():
    geometry = ImageGeometry.centred_cube(np.zeros(3), 10.0, 1.0)
    image = sitk_from_array(np.full(geometry.shape, 50.0, np.float32), geometry)
    with pytest.raises(EmptyMaskError, match="lower --t1-threshold"):
        brain_mask_from_t1(image, threshold=1000.0)


def test_vessel_threshold_user_value_and_island_removal():
    geometry = ImageGeometry.centred_cube(np.zeros(3), 30.0, 0.5)
    tof = np.full(geometry.shape, 50.0, np.float32)
    tof[10:50, 30, 30] = 300.0            # a vessel line: 40 voxels = 5 mm^3
    tof[5, 5, 5] = 400.0                  # a single-voxel artefact: 0.125 mm^3
    image = sitk_from_array(tof, geometry)
    brain = ThresholdResult(mask=np.ones(geometry.shape, bool), geometry=geometry, threshold=0, automatic=False)
    result = vessel_mask_from_tof(image, brain, threshold=200.0, min_island_mm3=1.0)
    assert result.mask.sum() == 40 and not result.mask[5, 5, 5]
    auto = vessel_mask_from_tof(image, brain, threshold=None, min_island_mm3=1.0)
    assert auto.automatic and auto.mask.sum() == 40
    with pytest.raises(EmptyMaskError, match="lower --tof-threshold"):
        vessel_mask_from_tof(image, brain, threshold=1000.0)


def test_distance_matches_scipy_exact_edt_anisotropic():
    rng = np.random.default_rng(3)
    mask = rng.random((30, 25, 20)) > 0.995
    spacing = np.array([0.7, 1.0, 1.6])
    expected = ndimage.distance_transform_edt(~mask, sampling=spacing)
    np.testing.assert_allclose(distance_to_mask_mm(mask, spacing), expected, atol=1e-4)


def _brain_and_structures(seed: int):
    """A ball of brain in a box, a structure inside it and one reaching out of it (as the CST does
    below the brain, or a vessel outside it)."""
    rng = np.random.default_rng(seed)
    shape = (48, 44, 40)
    ijk = np.indices(shape).transpose(1, 2, 3, 0)
    brain = np.linalg.norm((ijk - np.array([22, 21, 20])) * [1.0, 1.1, 0.9], axis=-1) < 15
    inside = brain & (rng.random(shape) < 0.002)
    reaching = np.zeros(shape, bool)
    reaching[20:23, 18:22, 2:20] = True
    return brain, inside, reaching


@pytest.mark.parametrize("seed", [0, 1])
def test_distances_on_the_brains_window_equal_the_whole_grids(seed):
    from CatheterRLPlannerLib.anatomy.segmentation import brain_window, distance_in_window_mm

    brain, inside, reaching = _brain_and_structures(seed)
    spacing = np.array([1.0, 1.0, 1.5])
    window = brain_window(~brain, inside, reaching)
    rest = np.ones(brain.shape, bool)
    rest[window] = False
    assert rest.any() and not (brain | inside | reaching)[rest].any()
    # The outside of the brain (and any set that holds it): exact everywhere.
    for mask in (~brain, ~brain | inside):
        np.testing.assert_array_equal(distance_in_window_mm(mask, spacing, window, 0.0),
                                      distance_to_mask_mm(mask, spacing))
    # A structure inside the window: exact inside it, the given value beyond.
    for mask in (inside, reaching, inside | reaching):
        got = distance_in_window_mm(mask, spacing, window, np.inf)
        np.testing.assert_allclose(got[window], distance_to_mask_mm(mask, spacing)[window], atol=1e-5)
        assert np.isinf(got[rest]).all()
    # A window that leaves part of the structure out: computed whole, then cut.
    small = brain_window(~brain)
    got = distance_in_window_mm(reaching, spacing, small, np.inf)
    np.testing.assert_array_equal(got[small], distance_to_mask_mm(reaching, spacing)[small])


def test_the_clearance_maps_on_the_window_are_exact_and_the_nogo_map_holds_around_the_brain():
    from CatheterRLPlannerLib.anatomy.structures import NOGO_BAND_VOXELS, clearance_maps

    brain, inside, reaching = _brain_and_structures(0)
    spacing = np.array([1.0, 1.0, 1.5])
    raw = {"outside_brain": ~brain, "vessels": inside, "cst": reaching}
    margins = {"outside_brain": 0.0, "vessels": 1.0, "cst": 2.0}
    clearance, nogo, depth = clearance_maps(raw, margins, spacing)
    whole = {name: distance_to_mask_mm(mask, spacing) - margins[name] for name, mask in raw.items()}
    expected_nogo = np.maximum(np.minimum(whole["vessels"], whole["cst"]), 0)
    np.testing.assert_allclose(depth, whole["outside_brain"], atol=1e-5)
    np.testing.assert_allclose(clearance, np.minimum(expected_nogo, np.maximum(whole["outside_brain"], 0)), atol=1e-5)
    band = ndimage.binary_dilation(brain, structure=np.ones((3, 3, 3), bool), iterations=NOGO_BAND_VOXELS)
    np.testing.assert_allclose(nogo[band], expected_nogo[band], atol=1e-5)
    assert np.isinf(nogo[~band]).all()
