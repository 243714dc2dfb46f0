"""What certifying the whole curve costs: plan times with the curve check that certifies every point
between samples, against the same planners checking the samples alone, side by side in one run.

    python Testing/Benchmarks/bench_curve_check.py [--folds 1-7] [--pairs 20] [--planners arcs,lattice,ga3c] [--out FILE]

The pairs are the evaluation's (``evaluate --dim 3``: the reduced cohort, 2 mm grids, seed 2020 +
fold) and the default objective and device. Each planner is prepared twice per grid, once under
each check (``space.curves.ALONG_CURVE``, read when a checker is made); each pair is planned by
both, in alternating order, after a plan of each that is not timed. Reported: the median plan time of each and their ratio (over all pairs
and over the pairs both solve), the feasible pairs of each, and the pairs whose answers differ.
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
from CatheterRLPlannerLib.evaluation.protocol import EvaluationConfig, draw_pairs, fold_grid, fold_planner  # noqa: E402
from CatheterRLPlannerLib.planning import PlanningProblem  # noqa: E402
from CatheterRLPlannerLib.planning.measure import plan_and_measure  # noqa: E402
from CatheterRLPlannerLib.space import curves  # noqa: E402

CHECKS = ("whole_curve", "samples")


def _prepared(name: str, grid, fold: int, config: EvaluationConfig, along_curve: bool):
    planner = fold_planner(name, config, fold)
    curves.ALONG_CURVE = along_curve
    try:
        planner.prepare(grid)
    finally:
        curves.ALONG_CURVE = True
    return planner


def _median(values):
    return float(np.median(values)) if values else None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--folds", default="1-7")
    parser.add_argument("--pairs", type=int, default=20)
    parser.add_argument("--planners", default="arcs,lattice,ga3c")
    parser.add_argument("--out")
    args = parser.parse_args()
    config = EvaluationConfig(dim=3, pairs=args.pairs)
    device = default_device()
    rows = {name: [] for name in args.planners.split(",")}
    for fold in parse_id_list(args.folds):
        grid = fold_grid(fold, config)
        pairs = draw_pairs(grid, args.pairs, config.seed + fold)
        for name in rows:
            planners = {check: _prepared(name, grid, fold, config, check == "whole_curve") for check in CHECKS}
            for planner in planners.values():       # not timed: the compiled kernels load on the first plan
                plan_and_measure(planner, PlanningProblem(grid, *pairs[0], device=device))
            for index, pair in enumerate(pairs):
                row = {"fold": fold, "pair": index}
                # The order alternates pair by pair: a plan can warm what the next one reads.
                for check in (CHECKS if index % 2 == 0 else CHECKS[::-1]):
                    problem = PlanningProblem(grid, *pair, device=device,
                                              budget_s=config.oracle_budget_s if name == "lattice" else None)
                    measured = plan_and_measure(planners[check], problem)
                    success = measured.result.success
                    row[check] = {"time_s": measured.result.time_s, "success": success,
                                  "length_mm": measured.metrics.length_mm if success else None}
                rows[name].append(row)
        print(f"fold {fold} done", file=sys.stderr)
    summary = {}
    for name, planned in rows.items():
        both = [r for r in planned if r["whole_curve"]["success"] and r["samples"]["success"]]
        entry = {"pairs": len(planned), "solved_by_both": len(both),
                 "answers_differ": sum(r["whole_curve"]["success"] != r["samples"]["success"] for r in planned),
                 "lengths_differ": sum(abs(r["whole_curve"]["length_mm"] - r["samples"]["length_mm"]) > 1e-6
                                       for r in both)}
        for check in CHECKS:
            entry[check] = {"feasible": sum(r[check]["success"] for r in planned),
                            "median_time_s": _median([r[check]["time_s"] for r in planned]),
                            "median_time_solved_s": _median([r[check]["time_s"] for r in both])}
        entry["time_ratio_all"] = entry["whole_curve"]["median_time_s"] / entry["samples"]["median_time_s"]
        if both:
            entry["time_ratio_solved"] = (entry["whole_curve"]["median_time_solved_s"]
                                          / entry["samples"]["median_time_solved_s"])
        summary[name] = entry
        print(json.dumps({name: entry}, indent=1))
    if args.out:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
        Path(args.out).write_text(json.dumps({"command": " ".join(["python", "Testing/Benchmarks/bench_curve_check.py"]
                                                                  + sys.argv[1:]),
                                              "commit": commit, "date": date.today().isoformat(), "summary": summary,
                                              "rows": rows}, indent=1) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
