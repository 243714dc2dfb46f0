"""What the no-go anatomy and the margin cost: lattice-feasible pairs per anatomy variant, and the
two objectives side by side.

    python Testing/Benchmarks/bench_margins.py [--patient 7] [--pairs 20] [--out FILE]

Variants are built from the same images (full resolution, 2 mm grid). The pairs are drawn on the
grid without the new anatomy, keeping those whose entry lies on the target's side of the estimated
midline; a pair counts for a variant when both ends are free in it and the lattice (10 s) finds a
feasible path. Then on the default grid's own evaluation pairs, arcs and the lattice plan with the
shortest and the safest objective, and the smallest no-go clearance (beyond the margins, from the
catheter's axis) and the plan times are compared in the same run.
"""

import argparse
import json
import subprocess
import sys
from datetime import date
from pathlib import Path

import numpy as np
from scipy.ndimage import map_coordinates

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "CatheterRLPlanner"))

from CatheterRLPlannerLib.anatomy import cohort  # noqa: E402
from CatheterRLPlannerLib.anatomy.build import GridConfig, TargetSpec, build_grid  # noqa: E402
from CatheterRLPlannerLib.device import default_device  # noqa: E402
from CatheterRLPlannerLib.evaluation.protocol import draw_pairs  # noqa: E402
from CatheterRLPlannerLib.planning import PlanningProblem, make_planner  # noqa: E402
from CatheterRLPlannerLib.planning.measure import plan_and_measure  # noqa: E402

VARIANTS = {
    "vessels, CST, boundary; no margin": dict(ventricles=False, sulci=False, midline=False, margin_mm=0.0),
    "+ ventricles, sulci, midline; margin 0": dict(margin_mm=0.0),
    "margin 0.5 mm": dict(margin_mm=0.5),
    "margin 1 mm (default)": dict(margin_mm=1.0),
    "margin 1 mm, sulci off": dict(sulci=False),
    "margin 1 mm, midline off": dict(midline=False),
    "margin 1 mm, ventricles off": dict(ventricles=False),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--patient", type=int, default=7)
    parser.add_argument("--pairs", type=int, default=20)
    parser.add_argument("--out")
    args = parser.parse_args()
    patient = cohort.get_patient(args.patient)
    grids = {name: build_grid(patient.t1, patient.tof, str(patient.cst_streamlines),
                              TargetSpec(name=patient.default_target), GridConfig(spacing_mm=2.0, **options),
                              structures_file=patient.structures)
             for name, options in VARIANTS.items()}
    plain, default = grids["vessels, CST, boundary; no margin"], grids["margin 1 mm (default)"]
    side = default.metadata["entry_hemisphere"]
    normal = np.asarray(side["normal_ras"])

    def same_side(cell) -> bool:
        ras = plain.index_to_ras_points(np.asarray(cell, float))
        return (ras @ normal - side["offset_mm"]) * side["sign"] > 0

    pairs = [pair for pair in draw_pairs(plain, 4 * args.pairs, seed=args.patient) if same_side(pair[0])][:args.pairs]
    lattice = make_planner("lattice")
    variants = {}
    for name, grid in grids.items():
        free = [pair for pair in pairs if not (grid.occupancy[pair[0]] or grid.occupancy[pair[1]])]
        feasible = sum(plan_and_measure(lattice, PlanningProblem(grid, *pair, device=default_device(), budget_s=10.0,
                                                                 objective="shortest")).result.success
                       for pair in free)
        variants[name] = {"free_pairs": len(free), "lattice_feasible": int(feasible)}
        print(json.dumps({name: variants[name]}))
    nogo = default.nogo_clearance().astype(float)
    objectives = {}
    evaluation_pairs = draw_pairs(default, args.pairs, seed=args.patient)
    for planner_name in ("arcs", "lattice"):
        planner = make_planner(planner_name)
        planner.prepare(default)
        for objective in ("shortest", "safest"):
            times, clearances, lengths, feasible_times = [], [], [], []
            for pair in evaluation_pairs:
                measured = plan_and_measure(planner, PlanningProblem(default, *pair, device=default_device(),
                                                                     objective=objective, budget_s=10.0))
                times.append(measured.result.time_s)
                if measured.result.success:
                    index = default.ras_to_index_points(measured.trajectory_ras)
                    clearances.append(float(map_coordinates(nogo, index.T, order=1).min()))
                    lengths.append(measured.metrics.length_mm)
                    feasible_times.append(measured.result.time_s)
            objectives[f"{planner_name} {objective}"] = {
                "feasible": len(clearances), "median_time_s": float(np.median(times)),
                "median_time_feasible_s": float(np.median(feasible_times)) if feasible_times else None,
                "median_min_nogo_clearance_mm": float(np.median(clearances)) if clearances else None,
                "median_length_mm": float(np.median(lengths)) if lengths else None}
            print(json.dumps({f"{planner_name} {objective}": objectives[f"{planner_name} {objective}"]}))
    if args.out:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
        Path(args.out).write_text(json.dumps({"command": " ".join(["python"] + sys.argv), "commit": commit,
                                              "date": date.today().isoformat(), "patient": args.patient,
                                              "radius_mm": default.catheter_radius_mm, "variants": variants,
                                              "objectives": objectives}, indent=2) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
