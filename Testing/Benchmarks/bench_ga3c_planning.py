"""Benchmark: GA3C planning time per plan, for each action space and rollout count, side by side in one run.

    .venv/bin/python Testing/Benchmarks/bench_ga3c_planning.py [--dim 3] [--patients 7|all|1,2,...]
                                                               [--pairs 20] [--repeats 3] [--out FILE.json]
                                                               [--competing N | --quiet-and-loaded]
                                                               [--spacing 2|1]

``--spacing 1`` plans on the patients' 1 mm grids (``grid``'s default) the pairs drawn on their 2 mm
grids (mapped through RAS to the 1 mm cells), so that both spacings plan the same anatomy and pairs.

``--competing N`` runs N CPU-bound processes (busy loops) from before the benchmark starts to its end,
as a user's plan meets a machine that is already busy. ``--quiet-and-loaded`` runs the benchmark
twice in fresh processes, quiet and with one competing process, and prints both side by side with
the ratio loaded / quiet of every median and 90th percentile. The thread policy
(``CatheterRLPlannerLib.threads``) is chosen once per process, when the first plan is prepared.

On the evaluation's grids of held-out patients (``evaluate``'s maps and pairs, each patient's fold
models trained without it), every configuration plans the same pairs ``--repeats`` times, the
configurations interleaved pair by pair so that a noisy machine slows them alike. Each plan's time
is the planner's own (model loading excluded: the planner caches its network, and one plan per
configuration warms it and the compiled kernels up first). A* on the same pairs is the reference.

Printed per configuration: success, the median and 90th-percentile time per plan, and the ratios
median / A* median and median / the issue's 3D target (50 ms per plan; the paper's GA3C took 109 ms
on a Titan XP GPU).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile

import numpy as np

from CatheterRLPlannerLib.evaluation import protocol
from CatheterRLPlannerLib.io_utils import write_json_atomic
from CatheterRLPlannerLib.planning import PlanningProblem, make_planner
from CatheterRLPlannerLib.planning.ga3c_planner import DEFAULT_K

TARGET_S = 0.050
STEERING_ROLLOUTS = (16, 32, 64)


def configurations(dim: int) -> dict[str, dict]:
    """The cell-move models at their default K; steering (half reversed) at several K, the default marked."""
    def label(action_space: str, k: int) -> str:
        kind = "grid" if action_space == "grid" else "steer, half reversed,"
        return f"{kind} K={k}" + (" (default)" if DEFAULT_K[action_space, dim] == k else "")

    options = {label("grid", DEFAULT_K["grid", dim]): {"action_space": "grid", "k": DEFAULT_K["grid", dim]}}
    for k in STEERING_ROLLOUTS:
        options[label("steer", k)] = {"action_space": "steer", "k": k}
    return options


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dim", type=int, choices=(2, 3), default=3)
    parser.add_argument("--patients", default="7", help="held-out patients: 'all' or a comma list (default 7)")
    parser.add_argument("--pairs", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", help="write the results as JSON")
    parser.add_argument("--competing", type=int, default=0, help="CPU-bound processes running meanwhile")
    parser.add_argument("--spacing", type=float, default=2.0, help="grid spacing in mm (default 2, the cohort's)")
    parser.add_argument("--quiet-and-loaded", action="store_true",
                        help="run quiet and with one competing process, in fresh processes, side by side")
    args = parser.parse_args(argv)
    if args.quiet_and_loaded:
        return _quiet_and_loaded(args)
    competitors = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.competing)]
    try:
        return _run(args)
    finally:
        for process in competitors:
            process.kill()
            process.wait()


def _quiet_and_loaded(args) -> int:
    results = {}
    for competing in (0, 1):
        with tempfile.NamedTemporaryFile(suffix=".json") as handle:
            command = [sys.executable, __file__, "--dim", str(args.dim), "--patients", args.patients, "--pairs",
                       str(args.pairs), "--repeats", str(args.repeats), "--competing", str(competing),
                       "--spacing", str(args.spacing), "--out", handle.name]
            subprocess.run(command, check=True)
            results[competing] = json.loads(open(handle.name).read())
    print(f"\n{'planner':48s} {'quiet median':>13s} {'p90':>8s} {'loaded median':>14s} {'p90':>8s} "
          f"{'median x':>9s} {'p90 x':>7s}")
    rows = []
    for quiet, loaded in zip(results[0]["rows"], results[1]["rows"]):
        row = {"planner": quiet["planner"], "quiet": quiet, "loaded": loaded,
               "median_ratio": loaded["time_s_median"] / quiet["time_s_median"],
               "p90_ratio": loaded["time_s_p90"] / quiet["time_s_p90"]}
        rows.append(row)
        print(f"{quiet['planner']:48s} {quiet['time_s_median'] * 1e3:11.1f}ms {quiet['time_s_p90'] * 1e3:6.1f}ms "
              f"{loaded['time_s_median'] * 1e3:12.1f}ms {loaded['time_s_p90'] * 1e3:6.1f}ms "
              f"{row['median_ratio']:9.2f} {row['p90_ratio']:7.2f}")
    print(f"threads: quiet {results[0].get('threads')}, loaded {results[1].get('threads')}")
    if args.out:
        write_json_atomic(args.out, {"dim": args.dim, "patients": results[0]["patients"], "pairs": args.pairs,
                                     "repeats": args.repeats, "quiet": results[0], "loaded": results[1],
                                     "rows": rows})
    return 0


def _same_pairs_on(patient: int, grid, pairs, spacing_mm: float, dim: int):
    """The patient's grid at ``spacing_mm`` and the pairs mapped onto it through RAS (pairs whose
    ends fall in an obstacle of the finer grid are left out)."""
    from CatheterRLPlannerLib.anatomy import cohort

    fine = cohort.get_grid(patient, "reduced", spacing_mm=spacing_mm)
    if dim == 2:
        fine = cohort.map2d_through_target(fine)
    mapped = []
    for entry, target in pairs:
        cells = [tuple(int(v) for v in np.rint(fine.ras_to_index_points(grid.index_to_ras_points(
            np.asarray([cell], float)))[0])) for cell in (entry, target)]
        if all(fine.contains_index(np.asarray([c]))[0] and not fine.occupancy[c] for c in cells):
            mapped.append((cells[0], cells[1]))
    return fine, mapped


def _run(args) -> int:
    from CatheterRLPlannerLib.threads import apply_thread_policy

    patients = list(range(1, 8)) if args.patients == "all" else [int(p) for p in args.patients.split(",")]
    config = protocol.EvaluationConfig(dim=args.dim)
    labels = ["A*"] + list(configurations(args.dim))
    times = {label: [] for label in labels}
    successes = {label: 0 for label in labels}
    for patient in patients:
        grid = protocol.fold_grid(patient, config)
        pairs = protocol.draw_pairs(grid, args.pairs, config.seed + patient)
        if args.spacing != config.grid_spacing_mm:
            grid, pairs = _same_pairs_on(patient, grid, pairs, args.spacing, args.dim)
        planners = {"A*": make_planner("astar")}
        for label, options in configurations(args.dim).items():
            model = protocol.fold_model_path(args.dim, patient, action_space=options["action_space"])
            planners[label] = make_planner("ga3c", model_path=str(model), **options)
        for planner in planners.values():                    # warm-up: model, kernels, caches
            planner.solve(PlanningProblem(grid, *pairs[0], seed=0))
        for _ in range(args.repeats):
            for index, (entry, target) in enumerate(pairs):
                for label, planner in planners.items():
                    result = planner.solve(PlanningProblem(grid, entry, target, seed=index))
                    times[label].append(result.time_s)
                    successes[label] += bool(result.success)
    reference = statistics.median(times["A*"])
    rows = []
    print(f"{args.dim}D, {args.spacing:g} mm grids, patients {','.join(map(str, patients))}, {args.pairs} pairs each "
          f"x {args.repeats} repeats ({len(times['A*'])} plans per planner)")
    print(f"{'planner':48s} {'success':>8s} {'median':>9s} {'p90':>9s} {'/ A*':>8s} {'/ 50 ms':>8s}")
    for label in labels:
        median = statistics.median(times[label])
        p90 = float(np.percentile(times[label], 90))
        success = successes[label] / len(times[label])
        row = {"planner": label, "success_rate": success, "time_s_median": median, "time_s_p90": p90,
               "ratio_to_astar": median / reference, "ratio_to_target": median / TARGET_S}
        rows.append(row)
        print(f"{label:48s} {success:8.1%} {median * 1e3:7.1f}ms {p90 * 1e3:7.1f}ms {row['ratio_to_astar']:8.1f} "
              f"{row['ratio_to_target']:8.2f}")
    threads = apply_thread_policy()
    print(f"threads per pool: {threads['threads']} ({threads['reason']}); competing processes: {args.competing}")
    if args.out:
        write_json_atomic(args.out, {"dim": args.dim, "patients": patients, "pairs": args.pairs,
                                     "repeats": args.repeats, "target_s": TARGET_S, "rows": rows,
                                     "competing": args.competing, "threads": threads, "spacing_mm": args.spacing})
    return 0


if __name__ == "__main__":
    sys.exit(main())
