"""Polylines sampled by arc length: the one sampling that trajectories and validity checks share."""

from __future__ import annotations

import numpy as np


def deduplicate(points: np.ndarray) -> np.ndarray:
    """The points without consecutive repeats (closer than 1e-9)."""
    keep = np.ones(len(points), dtype=bool)
    keep[1:] = np.linalg.norm(np.diff(points, axis=0), axis=1) > 1e-9
    return points[keep]


def arc_samples(points: np.ndarray, step_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Cumulative arc length at each point, and the arc lengths every ``step_mm`` (or a little less,
    to end exactly at the last point) from the first point to the last."""
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    count = max(1, int(np.ceil(arc[-1] / step_mm - 1e-9)))
    return arc, np.linspace(0.0, arc[-1], count + 1)


def resample_polyline(points: np.ndarray, step_mm: float) -> np.ndarray:
    """(M, 3) points every ``step_mm`` (or a little less, to end exactly at the last point) along a polyline."""
    points = deduplicate(np.asarray(points, dtype=float).reshape(-1, 3))
    if len(points) < 2:
        return points.copy()
    arc, targets = arc_samples(points, step_mm)
    return np.stack([np.interp(targets, arc, points[:, axis]) for axis in range(3)], axis=1)
