"""The one planner registry (OMPL registers its planners in one place too).

Every planner is a dataclass whose fields are its options; :func:`make_planner` checks the options
by name against those fields before constructing the planner, so a misspelt option is a clear
error, never a ``TypeError`` to parse.
"""

from __future__ import annotations

import dataclasses
import importlib

from ..errors import PlannerInputError
from .contract import Planner

# Each planner's module and class, imported when the planner is first made: importing the planning
# package loads neither torch (GA3C) nor the compiled kernels of the curvature planners.
PLANNERS: dict[str, tuple[str, str]] = {
    "astar": ("astar", "AStarPlanner"),
    "rrtstar": ("rrtstar", "RRTStarPlanner"),
    "ga3c": ("ga3c_planner", "GA3CPlanner"),
    "arcs": ("arcs", "ArcsPlanner"),
    "lattice": ("lattice", "LatticePlanner"),
}


def planner_names() -> list[str]:
    """The registered planners' names, sorted."""
    return sorted(PLANNERS)


def planner_options(name: str) -> list[str]:
    """The options (constructor fields) of a registered planner."""
    return [f.name for f in dataclasses.fields(_planner_class(name)) if f.init and not f.name.startswith("_")
            and f.name != "name"]


def make_planner(name: str, **options) -> Planner:
    """A planner by name (``astar``, ``rrtstar``, ``ga3c``, ``arcs``, ``lattice``) with its options, checked by name."""
    allowed = planner_options(name)
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        raise PlannerInputError(f"planner '{name}' has no option {', '.join(repr(o) for o in unknown)}; its options "
                                f"are {', '.join(allowed)}")
    return _planner_class(name)(**options)


def _planner_class(name: str) -> type:
    if name not in PLANNERS:
        raise PlannerInputError(f"unknown planner '{name}'; choose one of {', '.join(planner_names())}")
    module, cls = PLANNERS[name]
    return getattr(importlib.import_module(f"{__package__}.{module}"), cls)
