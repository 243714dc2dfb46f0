"""What saving a grid costs at each gzip level: the time and size of every volume of a 1 mm grid.

    python Testing/Benchmarks/bench_grid_save.py [--patient 7] [--spacing 1] [--repeats 3] [--out FILE]

The grid is the cohort patient's default one (no-go anatomy and margins). Each level writes the
same four volumes ``save_grid`` writes, ``repeats`` times; the minimum time is kept.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from datetime import date
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "CatheterRLPlanner"))

import nrrd  # noqa: E402

from CatheterRLPlannerLib.anatomy import cohort  # noqa: E402
from CatheterRLPlannerLib.anatomy.grid_io import NOGO_FILE, _as_3d_array, _nrrd_header  # noqa: E402

LEVELS = (9, 6, 1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--patient", type=int, default=7)
    parser.add_argument("--spacing", type=float, default=1.0)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out")
    args = parser.parse_args()
    grid = cohort.get_grid(args.patient, "full", spacing_mm=args.spacing)
    volumes = {"occupancy.nrrd": grid.occupancy.astype(np.uint8),
               "clearance_mm.nrrd": grid.clearance_mm.astype(np.float32), "labels.nrrd": grid.labels,
               NOGO_FILE: grid.nogo_clearance_mm.astype(np.float32)}
    header = _nrrd_header(grid)
    rows = {}
    with tempfile.TemporaryDirectory() as folder:
        for level in LEVELS:
            row = {}
            for name, array in volumes.items():
                path = Path(folder) / name
                times = []
                for _ in range(args.repeats):
                    started = time.perf_counter()
                    nrrd.write(str(path), _as_3d_array(grid, array), header=dict(header), index_order="F",
                               compression_level=level)
                    times.append(time.perf_counter() - started)
                row[name] = {"time_s": round(min(times), 3), "mb": round(os.path.getsize(path) / 1e6, 2)}
            row["total"] = {"time_s": round(sum(v["time_s"] for v in row.values()), 3),
                            "mb": round(sum(v["mb"] for v in row.values()), 2)}
            rows[level] = row
            print(f"level {level}: {row['total']['time_s']:.2f} s, {row['total']['mb']:.1f} MB  "
                  + ", ".join(f"{name} {v['time_s']:.2f} s {v['mb']:.1f} MB" for name, v in row.items()
                              if name != "total"))
    base = rows[LEVELS[0]]["total"]
    for level in LEVELS[1:]:
        total = rows[level]["total"]
        print(f"level {level} vs {LEVELS[0]}: {base['time_s'] / total['time_s']:.2f} x faster, "
              f"{total['mb'] / base['mb']:.3f} x the size")
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    result = {"command": " ".join(["python", "Testing/Benchmarks/bench_grid_save.py"] + sys.argv[1:]),
              "commit": commit, "date": date.today().isoformat(), "shape": list(grid.shape), "levels": rows}
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
