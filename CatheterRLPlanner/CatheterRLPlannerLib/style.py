"""The one style table: the colours of planners and anatomical structures, everywhere they are drawn.

The Slicer scene, the Markups files, the offscreen renders and the report's figures all take their
colours from here, so a planner or a structure looks the same in every picture. Colours are RGB in
[0, 1]; :func:`hex_color` gives matplotlib's form.
"""

from __future__ import annotations

PLANNER_LABELS = {"ga3c": "GA3C", "astar": "A*", "rrtstar": "RRT*", "arcs": "arcs", "lattice": "lattice"}
PLANNER_COLORS = {"ga3c": (0.1, 0.8, 0.1), "rrtstar": (1.0, 0.85, 0.0), "astar": (0.9, 0.2, 0.9),
                  "arcs": (1.0, 0.5, 0.0), "lattice": (0.0, 0.8, 0.8)}
OTHER_PLANNER_COLOR = (0.2, 0.6, 1.0)          # a planner not in the table
# The paper's Fig. 1 colours, vessels red and CST blue; the target dark grey, not the paper's yellow,
# which is also RRT*'s.
STRUCTURE_COLORS = {"vessels": (0.85, 0.1, 0.1), "cst": (0.1, 0.3, 0.9), "outside_brain": (0.5, 0.5, 0.5),
                    "margin": (1.0, 0.6, 0.8), "target": (0.25, 0.25, 0.25), "entry": (0.2, 0.8, 0.2),
                    "ventricles": (0.3, 0.75, 0.95), "sulci": (0.55, 0.85, 0.85), "midline": (0.6, 0.4, 0.8),
                    "avoid": (0.95, 0.5, 0.1)}
# Entry and target markers: colours no planner or structure has.
ENTRY_POINT_COLOR = (0.55, 0.3, 0.05)
TARGET_POINT_COLOR = (0.0, 0.0, 0.0)


def planner_color(name: str) -> tuple[float, float, float]:
    """A planner's RGB colour (a fixed blue for planners not in the table)."""
    return PLANNER_COLORS.get(name, OTHER_PLANNER_COLOR)


def hex_color(rgb) -> str:
    """``(r, g, b)`` in [0, 1] as ``#rrggbb``."""
    return "#" + "".join(f"{int(round(255 * min(1.0, max(0.0, c)))):02x}" for c in rgb)
