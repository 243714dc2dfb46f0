"""GA3C under a curvature rate bound on the leave-one-out pairs: the trained policy against its controls.

    python Testing/Benchmarks/bench_ga3c_ramped.py --untrained DIR --oracle RESULTS --out bench.json

Plans the leave-one-out pairs of ``evaluate --dim D --folds all --pairs 20`` (the same grids, pairs
and seeds) with the ramped GA3C fold models (``ga3c_steer_ramped_<D>d_fold<N>``) in these variants,
each at the device's rate:

* ``trained``: the fold model, the planner's defaults (64 rollouts, re-aimed insertions);
* ``untrained``: the same network with fresh weights (``untrained_folds.py --ramped``), the same
  rollouts, insertions and connections: only the policy differs;
* ``greedy``: the fold model's one greedy rollout (K = 1: no sampling, no re-aimed insertions);
* ``trained_k16``, ``untrained_k16``: a quarter of the rollouts;
* ``policy_only``: the fold model without the connection from the insertion (a path needs at least
  one policy step), and without re-aimed insertions: what the policy itself steers to;
* ``untrained_greedy``, ``untrained_policy_only``: the same with the untrained network.

The oracle's verdicts come from a committed protocol run at the same rate (``--oracle``: its
evaluation_3d.json, whose pairs are these), so the feasible counts are over its solvable pairs.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import time
from pathlib import Path

import numpy as np

from CatheterRLPlannerLib.anatomy.cohort import DEFAULT_PATIENT_IDS
from CatheterRLPlannerLib.device import default_device
from CatheterRLPlannerLib.evaluation.protocol import EvaluationConfig, draw_pairs, fold_grid
from CatheterRLPlannerLib.model.model_io import fold_model_path
from CatheterRLPlannerLib.planning import PlanningProblem, make_planner
from CatheterRLPlannerLib.planning.measure import plan_and_measure

VARIANTS = ("trained", "untrained", "greedy", "untrained_greedy", "trained_k16", "untrained_k16", "policy_only",
            "untrained_policy_only")


def planner_for(variant: str, dim: int, fold: int, untrained_dir: Path):
    model = fold_model_path(dim, fold, untrained_dir if variant.startswith("untrained") else None, "steer", True)
    options = {"model_path": str(model)}
    if variant.endswith("greedy"):
        options["k"] = 1
    if variant.endswith("_k16"):
        options["k"] = 16
    if variant.endswith("policy_only"):
        options.update(reaim_insertions=False, connect_at_insertion=False)
    return make_planner("ga3c", **options)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dim", type=int, choices=(2, 3), default=3)
    parser.add_argument("--rate", type=float, default=0.0014, help="the device's curvature rate bound (mm^-2)")
    parser.add_argument("--variants", default=",".join(VARIANTS))
    parser.add_argument("--folds", default=",".join(str(p) for p in DEFAULT_PATIENT_IDS))
    parser.add_argument("--untrained", required=True, help="folder of the untrained ramped fold models")
    parser.add_argument("--oracle", required=True, help="a protocol run's evaluation_<dim>d.json at the same rate")
    parser.add_argument("--out", required=True)
    args = parser.parse_args()
    device = default_device().with_overrides(max_curvature_rate_per_mm2=args.rate)
    config = EvaluationConfig(dim=args.dim, device=device)
    oracle = {(o["fold"], o["pair"]): o for o in json.loads(Path(args.oracle).read_text())["oracle"]}
    variants = [v for v in args.variants.split(",") if v]
    records = []
    for fold in (int(f) for f in args.folds.split(",")):
        grid = fold_grid(fold, config).with_catheter_radius(device.radius_mm)   # 2D: the slice through the target
        pairs = draw_pairs(grid, config.pairs, config.seed + fold)
        planners = {variant: planner_for(variant, args.dim, fold, Path(args.untrained)) for variant in variants}
        for variant, planner in planners.items():        # compile and load outside the timings
            planner.prepare(grid)
        for index, (entry, target) in enumerate(pairs):
            verdict = oracle[(fold, index)]
            assert np.allclose(verdict["entry_ras"], grid.index_to_ras_points(np.array(entry, float)), atol=0.006), \
                f"fold {fold} pair {index}: the oracle run planned other pairs"
            for variant, planner in planners.items():
                problem = PlanningProblem(grid, entry, target, seed=index, device=device, objective=config.objective)
                measured = plan_and_measure(planner, problem)
                stats = measured.result.stats
                records.append({"fold": fold, "pair": index, "variant": variant, "verdict": verdict["verdict"],
                                "oracle_length_mm": verdict.get("length_mm"), "success": measured.result.success,
                                "time_s": measured.result.time_s, "path_from": stats.get("path_from"),
                                "chosen_policy_steps": stats.get("chosen_policy_steps"),
                                "length_mm": measured.metrics.length_mm if measured.metrics else None,
                                "max_curvature_rate_per_mm2": (measured.metrics.max_curvature_rate_per_mm2
                                                               if measured.metrics else None),
                                "min_clearance_mm": measured.metrics.min_clearance_mm if measured.metrics else None})
        print(f"fold {fold}: " + ", ".join(
            f"{v} {sum(r['success'] for r in records if r['fold'] == fold and r['variant'] == v)}" for v in variants),
            flush=True)
    summary = {}
    for variant in variants:
        rows = [r for r in records if r["variant"] == variant]
        solvable = [r for r in rows if r["verdict"] == "solvable"]
        feasible = [r for r in rows if r["success"]]
        steered = [r for r in feasible if (r["chosen_policy_steps"] or 0) > 0]
        ratios = [r["length_mm"] / r["oracle_length_mm"] for r in feasible if r["oracle_length_mm"]]
        summary[variant] = {
            "pairs": len(rows), "oracle_solvable": len(solvable), "feasible": len(feasible),
            "feasible_on_solvable": sum(r["success"] for r in solvable),
            "feasible_share_of_solvable": sum(r["success"] for r in solvable) / max(1, len(solvable)),
            "steered_by_the_policy": len(steered),
            "median_time_s": float(np.median([r["time_s"] for r in rows])),
            "p90_time_s": float(np.percentile([r["time_s"] for r in rows], 90)),
            "median_length_over_oracle": float(np.median(ratios)) if ratios else None,
            "largest_rate_per_mm2": max((r["max_curvature_rate_per_mm2"] for r in feasible), default=None)}
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    payload = {"command": "python Testing/Benchmarks/bench_ga3c_ramped.py " + " ".join(
        f"--{k} {v}" for k, v in vars(args).items()), "commit": commit, "date": time.strftime("%Y-%m-%d"),
        "rate_per_mm2": args.rate, "summary": summary, "records": records}
    Path(args.out).write_text(json.dumps(payload, indent=1))
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
