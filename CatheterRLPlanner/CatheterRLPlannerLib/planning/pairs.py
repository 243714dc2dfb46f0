"""Batches of entry/target pairs: the pairs file every front end reads (``plan --pairs``, scripts).

A JSON list of ``{"entry_ras": [R, A, S], "target_ras": [R, A, S]}``, read with the library's JSON
limits and capped at :data:`MAX_BATCH_PAIRS`; every point must be three finite numbers.
"""

from __future__ import annotations

import math
from pathlib import Path

from ..errors import PlannerInputError
from ..io_utils import read_json_file

# A batch of more pairs than this is a mistake, not a plan (about 1 GB of records).
MAX_BATCH_PAIRS = 1_000_000


def read_pairs_file(path_text, what: str = "the pairs file") -> list[tuple[tuple[float, ...], tuple[float, ...]]]:
    """The batch file: a JSON list of {"entry_ras": [R, A, S], "target_ras": [R, A, S]}."""
    path = Path(path_text)
    payload = read_json_file(path, what)
    if not isinstance(payload, list) or not payload:
        raise PlannerInputError(f"{what} '{path}' must hold a non-empty JSON list of pairs")
    if len(payload) > MAX_BATCH_PAIRS:
        raise PlannerInputError(f"{what} '{path}' holds {len(payload):,} pairs; a batch may hold at most "
                                f"{MAX_BATCH_PAIRS:,}")
    pairs = []
    for index, item in enumerate(payload):
        points = []
        for key in ("entry_ras", "target_ras"):
            value = item.get(key) if isinstance(item, dict) else None
            if (not isinstance(value, list) or len(value) != 3
                    or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                               for v in value)):
                raise PlannerInputError(f"{what} '{path}': pair {index} needs {key} as three finite numbers")
            points.append(tuple(float(v) for v in value))
        pairs.append((points[0], points[1]))
    return pairs
