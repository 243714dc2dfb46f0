"""A training run's progress log: ``progress.csv``, one row per log window."""

from __future__ import annotations

import csv
from pathlib import Path

from ..io_utils import atomic_path

PROGRESS_NAME = "progress.csv"


def append_row(path: Path, row: dict) -> None:
    """Add one row (the header first, in a new file); floats to 6 significant digits."""
    new_file = not path.exists()
    with open(path, "a", encoding="utf-8") as handle:
        if new_file:
            handle.write(",".join(row) + "\n")
        handle.write(",".join(f"{v:.6g}" if isinstance(v, float) else str(v) for v in row.values()) + "\n")


def trim_rows(path: Path, env_steps: int) -> None:
    """Drop the rows logged after ``env_steps`` (a resumed run's checkpoint), so that the log never
    goes backwards in steps or time."""
    if not path.exists():
        return
    with open(path, newline="", encoding="utf-8") as handle:
        rows = list(csv.DictReader(handle))
        fields = list(rows[0]) if rows else []
    kept = [row for row in rows if float(row.get("env_steps", 0) or 0) <= env_steps]
    if len(kept) == len(rows):
        return
    with atomic_path(path) as tmp, open(tmp, "w", newline="", encoding="utf-8") as handle:
        writer = csv.DictWriter(handle, fieldnames=fields)
        writer.writeheader()
        writer.writerows(kept)
