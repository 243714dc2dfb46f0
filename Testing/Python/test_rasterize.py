"""Streamline and vessel rasterisation as tubes."""

import numpy as np

from CatheterRLPlannerLib.anatomy.geometry import ImageGeometry
from CatheterRLPlannerLib.anatomy.rasterize import rasterize_tubes

from conftest import oblique_geometry, ras_grid


def brute_force_tube(geometry, points, radius):
    """Voxel centres within ``radius`` of a polyline (exact distance to segments)."""
    ras = ras_grid(geometry).reshape(-1, 3)
    best = np.full(len(ras), np.inf)
    for a, b in zip(points[:-1], points[1:]):
        ab = b - a
        t = np.clip(((ras - a) @ ab) / (ab @ ab), 0, 1)
        best = np.minimum(best, np.linalg.norm(ras - (a + t[:, None] * ab), axis=1))
    return (best <= radius).reshape(geometry.shape)


def test_straight_streamline_matches_exact_cylinder():
    geometry = ImageGeometry.centred_cube(np.zeros(3), 40.0, 1.0)
    line = np.array([[-10.2, 0.3, -5.0], [12.7, 3.1, 6.0]])
    mask = rasterize_tubes([line], 2.5, geometry)
    exact = brute_force_tube(geometry, line, 2.5)
    # Union of balls sampled every half voxel may miss voxels only within a hair of the tube wall.
    assert not (mask & ~exact).any()
    missed = np.argwhere(exact & ~mask)
    if len(missed):
        ras = geometry.ijk_to_ras_points(missed)
        assert brute_force_tube_distance(ras, line).min() > 2.5 - 0.05


def brute_force_tube_distance(ras, points):
    best = np.full(len(ras), np.inf)
    for a, b in zip(points[:-1], points[1:]):
        ab = b - a
        t = np.clip(((ras - a) @ ab) / (ab @ ab), 0, 1)
        best = np.minimum(best, np.linalg.norm(ras - (a + t[:, None] * ab), axis=1))
    return best


def test_curved_streamline_on_oblique_anisotropic_grid():
    geometry = oblique_geometry((50, 40, 30), (0.7, 0.9, 1.4), (-17.0, -18.0, -20.0), (15.0, 5.0, -10.0))
    angle = np.linspace(0, np.pi, 40)
    line = np.stack([10 * np.cos(angle), 10 * np.sin(angle) - 2, np.linspace(-5, 5, 40)], axis=1)
    mask = rasterize_tubes([line], 1.5, geometry)
    exact = brute_force_tube(geometry, line, 1.5)
    assert (mask & ~exact).sum() == 0
    assert mask.sum() >= 0.97 * exact.sum()


def test_varying_radius_and_outside_points_are_clipped():
    geometry = ImageGeometry.centred_cube(np.zeros(3), 20.0, 1.0)
    line = np.array([[-30.0, 0, 0], [30.0, 0, 0]])
    mask = rasterize_tubes([line], [np.array([1.0, 3.0])], geometry)
    assert mask.any()
    # The radius grows from 1 at R=-30 to 3 at R=+30, so the right end is fatter.
    assert mask[-1].sum() > mask[0].sum()


def test_empty_input_gives_empty_mask():
    geometry = ImageGeometry.centred_cube(np.zeros(3), 10.0, 1.0)
    assert not rasterize_tubes([], 2.0, geometry).any()
