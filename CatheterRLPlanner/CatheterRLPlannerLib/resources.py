"""Where the shipped sample data and models live.

In a source checkout (and an editable install) they are the extension's top-level ``Resources/``
folder; a wheel carries the same files as the package ``CatheterRLPlannerLib._resources``; an
installed Slicer extension has them beside the module's own ``Resources/`` (see its CMakeLists).
``CATHETER_RL_PLANNER_RESOURCES`` overrides both.
"""

from __future__ import annotations

import os
from pathlib import Path

from .errors import InputReadError


def resources_dir() -> Path:
    override = os.environ.get("CATHETER_RL_PLANNER_RESOURCES")
    candidates = [Path(override)] if override else []
    here = Path(__file__).resolve().parent
    # A source checkout; a wheel; an installed Slicer extension (qt-scripted-modules/Resources).
    candidates += [here.parents[1] / "Resources", here / "_resources", here.parent / "Resources"]
    for candidate in candidates:
        if (candidate / "SampleData").is_dir():
            return candidate
    raise InputReadError("the shipped Resources folder was not found; reinstall the package or set "
                         "CATHETER_RL_PLANNER_RESOURCES to the extension's Resources folder")


def sample_data_path(name: str) -> Path:
    path = resources_dir() / "SampleData" / name
    if not path.exists():
        raise InputReadError(f"shipped sample file '{name}' is missing from {path.parent}; reinstall the package")
    return path


def models_dir() -> Path:
    return resources_dir() / "Models"
