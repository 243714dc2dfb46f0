"""arcs and lattice on patient 7's 1 mm and 2 mm grids, quiet and beside a competing CPU-bound
process, against A* in the same run (the baseline of each ratio).

    python Testing/Benchmarks/bench_curvature_spacing.py [--pairs 20] [--competing]

Pairs are drawn on each grid by the evaluation protocol's rule (seed 2027). Prints per spacing the
median plan time of each planner, its ratio to A*'s, and how many pairs each solves feasibly.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

import numpy as np

from CatheterRLPlannerLib.anatomy import cohort
from CatheterRLPlannerLib.evaluation.protocol import draw_pairs
from CatheterRLPlannerLib.planning import PlanningProblem, make_planner
from CatheterRLPlannerLib.planning.measure import plan_and_measure


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--pairs", type=int, default=20)
    parser.add_argument("--competing", action="store_true", help="run one CPU-bound process beside the plans")
    args = parser.parse_args()
    rival = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if args.competing else None
    try:
        out = {}
        for spacing in (2.0, 1.0):
            grid = cohort.get_grid(7, "reduced" if spacing == 2.0 else "full", spacing_mm=spacing)
            pairs = draw_pairs(grid, args.pairs, 2027)
            row = {}
            for name in ("astar", "arcs", "lattice"):
                planner = make_planner(name)
                planner.prepare(grid)
                plan_and_measure(planner, PlanningProblem(grid, *pairs[0]))      # compile and warm up
                times, feasible = [], 0
                for index, (entry, target) in enumerate(pairs):
                    measured = plan_and_measure(planner, PlanningProblem(grid, entry, target, seed=index))
                    times.append(measured.result.time_s)
                    feasible += measured.result.success
                row[name] = {"median_ms": 1000 * float(np.median(times)), "feasible": feasible}
            for name in ("arcs", "lattice"):
                row[name]["ratio_to_astar"] = row[name]["median_ms"] / row["astar"]["median_ms"]
            out[f"{spacing:g} mm"] = row
            print(f"{spacing:g} mm {'(competing process)' if args.competing else '(quiet)'}: {json.dumps(row)}",
                  flush=True)
    finally:
        if rival is not None:
            rival.kill()


if __name__ == "__main__":
    main()
