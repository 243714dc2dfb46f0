"""Benchmark: GA3C planning time per plan, for each action space and rollout count, side by side in one run.

    .venv/bin/python Testing/Benchmarks/bench_ga3c_planning.py [--dim 3] [--patients 7|all|1,2,...]
                                                               [--pairs 20] [--repeats 3] [--out FILE.json]
                                                               [--competing N | --quiet-and-loaded |
                                                                --speed-targets]
                                                               [--spacing 2|1]

``--spacing 1`` plans on the patients' 1 mm grids (``grid``'s default) the pairs drawn on their 2 mm
grids (mapped through RAS to the 1 mm cells), so that both spacings plan the same anatomy and pairs.

``--speed-targets`` measures every speed target in one run, each part in a fresh process:
GA3C against A* at 2 mm (quiet, then with one competing process) and at 1 mm; RRT*'s search share
with a 1 s budget and every planner's ``prepare_s`` on patient 7's 256^3 1 mm grid, through the batch
CLI; the demo from empty caches (``NUMBA_CACHE_DIR`` and ``CATHETER_RL_PLANNER_CACHE`` new folders)
and warm. It prints each target beside its measurement, met or missed.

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
median / A* median and median / the 3D target (50 ms per plan; the paper's GA3C took 109 ms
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
from CatheterRLPlannerLib.planning.ga3c_policy import DEFAULT_K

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
    parser.add_argument("--speed-targets", action="store_true",
                        help="measure every speed target (GA3C at 2 and 1 mm, loaded, RRT*, preparation, demo)")
    args = parser.parse_args(argv)
    if args.quiet_and_loaded:
        return _quiet_and_loaded(args)
    if args.speed_targets:
        return _speed_targets(args)
    competitors = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.competing)]
    try:
        return _run(args)
    finally:
        for process in competitors:
            process.kill()
            process.wait()


def _quiet_and_loaded(args) -> int:
    results = {competing: _fresh_run(args, competing, args.spacing) for competing in (0, 1)}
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


def _fresh_run(args, competing: int, spacing_mm: float) -> dict:
    """This benchmark in a fresh process (its own thread policy and caches), its JSON results."""
    with tempfile.NamedTemporaryFile(suffix=".json") as handle:
        command = [sys.executable, __file__, "--dim", str(args.dim), "--patients", args.patients, "--pairs",
                   str(args.pairs), "--repeats", str(args.repeats), "--competing", str(competing),
                   "--spacing", str(spacing_mm), "--out", handle.name]
        subprocess.run(command, check=True)
        return json.loads(open(handle.name).read())


def _cli() -> list[str]:
    """The installed command, as a user runs it."""
    from pathlib import Path

    script = Path(sys.executable).with_name("catheter-rl-planner")
    if script.exists():
        return [str(script)]
    return [sys.executable, "-c", "import sys; from CatheterRLPlannerLib.cli import main; sys.exit(main())"]


def _batch_on_fine_grid(folder) -> dict:
    """RRT*'s search share (1 s budget) and each planner's preparation on patient 7's 1 mm grid,
    5 pairs drawn on it, through ``plan --grid --pairs`` (a fresh process per planner)."""
    from pathlib import Path

    from CatheterRLPlannerLib.anatomy import cohort
    from CatheterRLPlannerLib.anatomy.grid_io import save_grid

    folder = Path(folder)
    grid = cohort.get_grid(7, "reduced", spacing_mm=1.0)
    save_grid(grid, folder / "grid_1mm")
    pairs = protocol.draw_pairs(grid, 5, 2027)
    pairs_file = folder / "pairs.json"
    pairs_file.write_text(json.dumps([{"entry_ras": grid.index_to_ras_points(np.asarray(e, float)).tolist(),
                                       "target_ras": grid.index_to_ras_points(np.asarray(t, float)).tolist()}
                                      for e, t in pairs]), encoding="utf-8")
    out = {"shape": list(grid.shape)}
    for planner in ("rrtstar", "ga3c", "arcs", "lattice", "astar"):
        command = _cli() + ["plan", "--grid", str(folder / "grid_1mm"), "--pairs", str(pairs_file),
                            "--planner", planner] + (["--budget-s", "1"] if planner == "rrtstar" else [])
        done = subprocess.run(command, capture_output=True, text=True)
        if done.returncode not in (0, 1):          # 1: some pair has no path, which is an answer
            raise RuntimeError(f"{' '.join(command)} failed: {done.stderr.strip()[-500:]}")
        batch = json.loads(done.stdout)
        out[planner] = {"prepare_s": batch["prepare_s"]}
        if planner == "rrtstar":
            out[planner]["search_share"] = [r["stats"]["search_s"] / r["time_s"] for r in batch["results"]]
    return out


def _demo_times(folder) -> dict:
    """Whole-process wall seconds of ``demo``: from new, empty caches, then warm (the second of two
    runs on the caches the first filled)."""
    import os
    import time
    from pathlib import Path

    folder = Path(folder)
    cold_env = {**os.environ, "NUMBA_CACHE_DIR": str(folder / "numba"),
                "CATHETER_RL_PLANNER_CACHE": str(folder / "cache")}
    times = {}
    for label, env, runs in (("cold", cold_env, 1), ("warm", None, 2)):
        for run in range(runs):
            started = time.perf_counter()
            subprocess.run(_cli() + ["demo", "--out", str(folder / f"demo_{label}_{run}")], check=True, env=env,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            times[label] = time.perf_counter() - started
    return times


def _speed_targets(args) -> int:
    quiet = _fresh_run(args, 0, 2.0)
    loaded = _fresh_run(args, 1, 2.0)
    fine = _fresh_run(args, 0, 1.0)
    with tempfile.TemporaryDirectory() as folder:
        batch = _batch_on_fine_grid(folder)
        demo = _demo_times(folder)

    def row(result, label):
        return next(r for r in result["rows"] if r["planner"] == label)

    default = next(label for label in configurations(args.dim) if label.startswith("steer") and "default" in label)
    q2, l2, f1 = row(quiet, default), row(loaded, default), row(fine, default)
    ms = 1e3
    astar_2mm, astar_1mm = row(quiet, "A*")["time_s_median"] * ms, row(fine, "A*")["time_s_median"] * ms
    checks = [
        ("2 mm: GA3C median <= 50 ms", f"{q2['time_s_median'] * ms:.1f} ms", q2["time_s_median"] <= TARGET_S),
        ("2 mm: GA3C p90 <= 150 ms", f"{q2['time_s_p90'] * ms:.1f} ms", q2["time_s_p90"] <= 0.150),
        ("2 mm: GA3C median <= 2x A*", f"{q2['ratio_to_astar']:.2f}x (A* {astar_2mm:.1f} ms)",
         q2["ratio_to_astar"] <= 2.0),
        ("1 mm: GA3C median <= 50 ms", f"{f1['time_s_median'] * ms:.1f} ms", f1["time_s_median"] <= TARGET_S),
        ("1 mm: GA3C p90 <= 150 ms", f"{f1['time_s_p90'] * ms:.1f} ms", f1["time_s_p90"] <= 0.150),
        ("1 mm: GA3C median <= 1x A*", f"{f1['ratio_to_astar']:.2f}x (A* {astar_1mm:.1f} ms)",
         f1["ratio_to_astar"] <= 1.0),
        ("loaded median <= 2x quiet", f"{l2['time_s_median'] / q2['time_s_median']:.2f}x "
         f"({l2['time_s_median'] * ms:.1f} against {q2['time_s_median'] * ms:.1f} ms)",
         l2["time_s_median"] <= 2 * q2["time_s_median"]),
        ("RRT* (1 s, 256^3 1 mm): >= 90 % search", f"{min(batch['rrtstar']['search_share']):.1%} (the least of 5)",
         min(batch["rrtstar"]["search_share"]) >= 0.9),
        ("preparation <= 3 s (256^3 1 mm)", ", ".join(f"{name} {batch[name]['prepare_s']:.2f} s"
                                                      for name in ("ga3c", "arcs", "lattice", "rrtstar", "astar")),
         max(batch[name]["prepare_s"] for name in ("ga3c", "arcs", "lattice", "rrtstar", "astar")) <= 3.0),
        ("demo from empty caches <= 120 s", f"{demo['cold']:.1f} s", demo["cold"] <= 120.0),
        ("warm demo <= 30 s", f"{demo['warm']:.1f} s", demo["warm"] <= 30.0),
    ]
    print(f"\n{'target':42s} {'measured':58s} verdict")
    for target, measured, met in checks:
        print(f"{target:42s} {measured:58s} {'met' if met else 'MISSED'}")
    if args.out:
        write_json_atomic(args.out, {"quiet_2mm": quiet, "loaded_2mm": loaded, "quiet_1mm": fine, "batch_1mm": batch,
                                     "demo_wall_s": demo, "checks": [{"target": t, "measured": m, "met": bool(ok)}
                                                                     for t, m, ok in checks]})
    return 0 if all(ok for _, _, ok in checks) else 1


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
