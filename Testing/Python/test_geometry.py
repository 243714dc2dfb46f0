"""IJK <-> RAS geometry, and physical-space resampling of oblique, anisotropic inputs."""

import numpy as np
import pytest
import SimpleITK as sitk
from hypothesis import given, settings, strategies as st

from CatheterRLPlannerLib.anatomy.geometry import (LPS_TO_RAS, ImageGeometry, array_from_sitk, geometry_covering,
                                                   sitk_from_array)
from CatheterRLPlannerLib.anatomy.segmentation import resample_mask

from conftest import oblique_geometry


@settings(max_examples=50, deadline=None)
@given(st.tuples(*[st.floats(-80, 80)] * 3), st.tuples(*[st.floats(0.3, 3.0)] * 3),
       st.tuples(*[st.floats(-40, 40)] * 3))
def test_ijk_ras_round_trip(origin, spacing, degrees):
    geometry = oblique_geometry((20, 30, 40), spacing, origin, degrees)
    ijk = np.array([[0, 0, 0], [19, 29, 39], [3.25, 7.5, 11.75]])
    ras = geometry.ijk_to_ras_points(ijk)
    np.testing.assert_allclose(geometry.ras_to_ijk_points(ras), ijk, atol=1e-9)
    np.testing.assert_allclose(geometry.spacing_mm, spacing, rtol=1e-12)


def test_sitk_geometry_matches_ijk_to_ras():
    geometry = oblique_geometry((7, 8, 9), (0.5, 1.25, 2.0), (10.0, -20.0, 30.0))
    image = sitk_from_array(np.zeros(geometry.shape, np.uint8), geometry)
    # SimpleITK works in LPS: its physical point of an index must be our RAS point with R and A negated.
    for index in [(0, 0, 0), (6, 0, 3), (2, 7, 8)]:
        lps = np.array(image.TransformIndexToPhysicalPoint(index))
        ras = geometry.ijk_to_ras_points(np.array(index, float))
        np.testing.assert_allclose(lps, ras * np.array([-1, -1, 1]), atol=1e-9)
    again = ImageGeometry.from_sitk(image)
    np.testing.assert_allclose(again.ijk_to_ras, geometry.ijk_to_ras, atol=1e-12)
    np.testing.assert_allclose(again.ijk_to_lps, LPS_TO_RAS @ geometry.ijk_to_ras)


def test_array_axes_are_ijk():
    geometry = ImageGeometry(shape=(3, 4, 5), ijk_to_ras=np.eye(4))
    array = np.arange(60).reshape(3, 4, 5)
    image = sitk_from_array(array.astype(np.int32), geometry)
    assert image.GetSize() == (3, 4, 5)
    assert image[2, 3, 4] == array[2, 3, 4]
    np.testing.assert_array_equal(array_from_sitk(image), array)


@pytest.mark.parametrize("mode", ["conservative", "majority"])
def test_known_point_in_oblique_anisotropic_input_lands_in_right_voxel(mode):
    source = oblique_geometry((60, 50, 40), (0.4, 0.55, 0.9), (-11.0, 7.0, -13.0), (17.0, -9.0, 23.0))
    mask = np.zeros(source.shape, bool)
    source_index = (31, 22, 17)
    mask[source_index] = True
    point_ras = source.ijk_to_ras_points(np.array(source_index, float))
    target = ImageGeometry.centred_cube(np.zeros(3), 64.0, 1.0)
    out = resample_mask(mask, source, target, mode=mode)
    expected = tuple(np.round(target.ras_to_ijk_points(point_ras)).astype(int))
    if mode == "conservative":
        assert out[expected], "a sub-voxel structure must mark the voxel that holds it"
        hits = np.argwhere(out)
        assert np.abs(hits - np.array(expected)).max() <= 1
    else:
        # A structure far smaller than the output voxel has no majority anywhere.
        assert not out.any()


def test_conservative_resampling_keeps_thin_vessel():
    source = ImageGeometry(shape=(100, 100, 20), ijk_to_ras=np.diag([0.3, 0.3, 0.45, 1.0]))
    mask = np.zeros(source.shape, bool)
    mask[37, :, 10] = True                      # a 0.3 mm wide line along A
    target = ImageGeometry.centred_cube(source.ijk_to_ras_points(np.array([49.5, 49.5, 9.5])), 30.0, 1.0)
    out = resample_mask(mask, source, target, mode="conservative")
    line_ras = source.ijk_to_ras_points(np.array([[37, j, 10] for j in range(5, 95, 7)], float))
    cells = np.round(target.ras_to_ijk_points(line_ras)).astype(int)
    assert all(out[tuple(c)] for c in cells)


def test_geometry_covering_contains_box():
    rotation = oblique_geometry((1, 1, 1), (1, 1, 1), (0, 0, 0), (10, 20, 30)).direction_ras
    geometry = geometry_covering(np.array([-50., -60., -40.]), np.array([50., 70., 60.]), (0.8, 0.8, 1.2), rotation)
    corners = np.array([[x, y, z] for x in (-50, 50) for y in (-60, 70) for z in (-40, 60)], float)
    assert geometry.contains_ijk(geometry.ras_to_ijk_points(corners)).all()
    assert geometry.is_oblique()


def _resample_whole(mask, source, target, mode):
    """The reference: the mask resampled onto every voxel of the target grid (no window)."""
    from scipy import ndimage as nd
    values = mask.astype(np.uint8)
    if mode == "conservative":
        width = np.abs(source.direction_ras.T @ target.ijk_to_ras[:3, :3]).sum(axis=1)
        pool = np.maximum(1, np.ceil(width / source.spacing_mm - 1e-6).astype(int))
        if np.any(pool > 1):
            values = nd.maximum_filter(values, size=tuple(int(p) for p in pool), mode="constant")
    image = sitk_from_array(values if mode == "conservative" else values.astype(np.float32), source)
    kind = sitk.sitkUInt8 if mode == "conservative" else sitk.sitkFloat32
    out = array_from_sitk(sitk.Resample(image, target.to_sitk_reference(kind), sitk.Transform(),
                                        sitk.sitkNearestNeighbor if mode == "conservative" else sitk.sitkLinear,
                                        0.0, kind))
    return out > 0 if mode == "conservative" else out >= 0.5


@pytest.mark.parametrize("mode", ["conservative", "majority"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_resampling_only_the_masks_window_gives_the_whole_grids_result(mode, seed):
    rng = np.random.default_rng(seed)
    source = oblique_geometry((40, 36, 30), (0.7, 0.9, 1.3), tuple(rng.uniform(-20, 0, 3)), tuple(rng.uniform(-30, 30, 3)))
    mask = np.zeros(source.shape, bool)
    lo = rng.integers(0, 15, 3)
    mask[tuple(slice(a, a + int(n)) for a, n in zip(lo, rng.integers(4, 14, 3)))] = True
    mask &= rng.random(source.shape) < 0.7
    mask[0, 0, 0] = seed == 2                    # a voxel at the source's corner
    target = ImageGeometry.centred_cube(source.ijk_to_ras_points(np.array([20.0, 18.0, 15.0])), 40.0, 1.1)
    np.testing.assert_array_equal(resample_mask(mask, source, target, mode=mode),
                                  _resample_whole(mask, source, target, mode))


def test_a_mask_outside_the_target_grid_resamples_to_nothing():
    source = ImageGeometry(shape=(10, 10, 10), ijk_to_ras=np.eye(4))
    target = ImageGeometry.centred_cube(np.array([100.0, 0, 0]), 10.0, 1.0)
    assert not resample_mask(np.ones(source.shape, bool), source, target, mode="majority").any()
    assert not resample_mask(np.zeros(source.shape, bool), source, target, mode="conservative").any()
