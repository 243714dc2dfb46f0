"""The two objectives on the leave-one-out pairs, side by side in one run: plan time, feasible
pairs, the smallest no-go clearance and the length, for the lattice and arcs.

    python Testing/Benchmarks/bench_objectives.py [--folds 1-7] [--pairs 20] [--planners lattice,arcs] [--out FILE]

The pairs are the evaluation's (``evaluate --dim 3``: the reduced cohort, 2 mm grids, seed 2020 +
fold). For each pair the planner plans with both objectives, in alternating order, so both see
the same machine state; the ratio of the medians is taken over all pairs and over the pairs
both objectives solve.
"""

import argparse
import json
import subprocess
import sys
from datetime import date
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "CatheterRLPlanner"))

from CatheterRLPlannerLib.cli.common import parse_id_list  # noqa: E402
from CatheterRLPlannerLib.device import default_device  # noqa: E402
from CatheterRLPlannerLib.evaluation.protocol import EvaluationConfig, draw_pairs, fold_grid  # noqa: E402
from CatheterRLPlannerLib.planning import PlanningProblem, make_planner  # noqa: E402
from CatheterRLPlannerLib.planning.measure import plan_and_measure  # noqa: E402
from CatheterRLPlannerLib.space.validity import clearance_along  # noqa: E402

OBJECTIVES = ("shortest", "safest")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--folds", default="1-7")
    parser.add_argument("--pairs", type=int, default=20)
    parser.add_argument("--planners", default="lattice,arcs")
    parser.add_argument("--out")
    args = parser.parse_args()
    config = EvaluationConfig(dim=3, pairs=args.pairs)
    device = default_device()
    rows = {name: [] for name in args.planners.split(",")}
    for fold in parse_id_list(args.folds):
        grid = fold_grid(fold, config)
        pairs = draw_pairs(grid, args.pairs, config.seed + fold)
        for name in rows:
            planner = make_planner(name)
            planner.prepare(grid)
            for index, pair in enumerate(pairs):
                row = {"fold": fold, "pair": index}
                # The order alternates pair by pair: a plan can warm what the next one reads.
                for objective in (OBJECTIVES if index % 2 == 0 else OBJECTIVES[::-1]):
                    problem = PlanningProblem(grid, *pair, device=device, objective=objective,
                                              budget_s=config.oracle_budget_s if name == "lattice" else None)
                    measured = plan_and_measure(planner, problem)
                    row[objective] = {"time_s": measured.result.time_s, "success": measured.result.success}
                    if measured.result.success:
                        nogo = clearance_along(grid, measured.trajectory_ras, nogo=True)
                        row[objective].update(min_nogo_mm=float(nogo.min()), length_mm=measured.metrics.length_mm)
                rows[name].append(row)
        print(f"fold {fold} done", file=sys.stderr)
    summary = {}
    for name, planned in rows.items():
        both = [r for r in planned if r["shortest"]["success"] and r["safest"]["success"]]
        entry = {"pairs": len(planned), "solved_by_both": len(both)}
        for objective in OBJECTIVES:
            entry[objective] = {
                "feasible": sum(r[objective]["success"] for r in planned),
                "median_time_s": float(np.median([r[objective]["time_s"] for r in planned])),
                "median_time_solved_s": float(np.median([r[objective]["time_s"] for r in both])) if both else None,
                "median_min_nogo_mm": float(np.median([r[objective]["min_nogo_mm"] for r in both])) if both else None,
                "median_length_mm": float(np.median([r[objective]["length_mm"] for r in both])) if both else None}
        entry["time_ratio_all"] = entry["safest"]["median_time_s"] / entry["shortest"]["median_time_s"]
        if both:
            entry["time_ratio_solved"] = entry["safest"]["median_time_solved_s"] / entry["shortest"]["median_time_solved_s"]
        summary[name] = entry
        print(json.dumps({name: entry}, indent=1))
    if args.out:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
        Path(args.out).write_text(json.dumps({"command": " ".join(["python", "Testing/Benchmarks/bench_objectives.py"]
                                                                  + sys.argv[1:]),
                                              "commit": commit, "date": date.today().isoformat(), "summary": summary,
                                              "rows": rows}, indent=1) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
