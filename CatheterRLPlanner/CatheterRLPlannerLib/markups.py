"""Slicer Markups JSON (``.mrk.json``, schema v1.0.3) for trajectories, written without Slicer."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from .io_utils import atomic_path
from .style import PLANNER_COLORS

MARKUPS_SCHEMA = ("https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/Resources/"
                  "Schema/markups-schema-v1.0.3.json#")


def curve_markup(points_ras: np.ndarray, name: str, color=PLANNER_COLORS["ga3c"], measurements: dict | None = None,
                 description: str = "") -> dict:
    """One Curve markup in LPS (Slicer's file convention), control points at the trajectory samples."""
    points_lps = np.asarray(points_ras, dtype=float).reshape(-1, 3) * np.array([-1.0, -1.0, 1.0])
    control_points = [{"id": str(i + 1), "label": f"{name}-{i + 1}", "description": description if i == 0 else "",
                       "associatedNodeID": "", "position": [float(v) for v in p],
                       "orientation": [-1.0, -0.0, -0.0, -0.0, -1.0, -0.0, 0.0, 0.0, 1.0], "selected": True,
                       "locked": True, "visibility": True, "positionStatus": "defined"}
                      for i, p in enumerate(points_lps)]
    measurement_items = [{"name": key, "enabled": True, "value": float(value), "units": units,
                          "printFormat": "%-#4.4g%s"} for key, (value, units) in (measurements or {}).items()]
    return {"type": "Curve", "name": name, "coordinateSystem": "LPS", "coordinateUnits": "mm", "locked": True,
            "fixedNumberOfControlPoints": False, "labelFormat": "%N-%d",
            "lastUsedControlPointNumber": len(control_points), "controlPoints": control_points,
            "measurements": measurement_items,
            "display": {"visibility": True, "opacity": 1.0, "color": list(color), "selectedColor": list(color),
                        "propertiesLabelVisibility": False, "pointLabelsVisibility": False, "textScale": 3.0,
                        "glyphType": "Sphere3D", "glyphScale": 1.0, "glyphSize": 1.0, "useGlyphScale": True,
                        "sliceProjection": False, "lineThickness": 0.5, "lineColorFadingStart": 1.0,
                        "lineColorFadingEnd": 10.0, "lineColorFadingSaturation": 1.0,
                        "lineColorFadingHueOffset": 0.0, "handlesInteractive": False, "snapMode": "toVisibleSurface"}}


def markups_text(markups: list[dict]) -> str:
    """The ``.mrk.json`` file's text for ``markups``."""
    return json.dumps({"@schema": MARKUPS_SCHEMA, "markups": markups}, indent=2) + "\n"


def write_markups(path: str | os.PathLike, markups: list[dict]) -> None:
    with atomic_path(path) as tmp:
        Path(tmp).write_text(markups_text(markups), encoding="utf-8")


def read_curve_points_ras(path: str | os.PathLike) -> list[np.ndarray]:
    """Control points (RAS) of every curve in a ``.mrk.json``."""
    payload = json.loads(Path(path).read_text(encoding="utf-8"))
    curves = []
    for markup in payload["markups"]:
        points = np.array([cp["position"] for cp in markup.get("controlPoints", [])], dtype=float).reshape(-1, 3)
        if markup.get("coordinateSystem", "LPS") == "LPS":
            points = points * np.array([-1.0, -1.0, 1.0])
        curves.append(points)
    return curves
