"""Curvature-constrained planners on the leave-one-out pairs, against an independent brute force.

For the 7 patients x 20 pairs of the evaluation protocol (the pairs ``evaluate --folds all`` plans),
in 2D and 3D:

* **brute force, single arcs**: an independent reference written with numpy and the library's
  Python clearance interpolation only (``space.validity.clearance_along``, scipy's
  ``map_coordinates``): every single circular arc from the entry to the target with curvature <=
  kappa_max, over a fine grid of insertion headings (angle to the chord) and bending planes,
  sampled every 0.5 mm, and the straight line, feasible when inside the grid with clearance >= the
  catheter radius at every sample (the metrics' rule);
* ``arcs`` (and ``lattice`` when registered), planned and measured as the CLI does.

It prints, per dimension, how many pairs each solves, whether ``arcs`` solves every pair the brute
force solves, and the planners' times (median, p90) beside A*'s on the same pairs (a baseline of
the same run). Results go to ``results/bench_curvature_planners.json``.

    python Testing/Benchmarks/bench_curvature_planners.py [--dims 2,3] [--theta 120] [--planes 180]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from CatheterRLPlannerLib.device import default_device
from CatheterRLPlannerLib.evaluation import protocol
from CatheterRLPlannerLib.planning import PlanningProblem, make_planner
from CatheterRLPlannerLib.planning.registry import PLANNERS
from CatheterRLPlannerLib.planning.measure import plan_and_measure
from CatheterRLPlannerLib.space.validity import clearance_along

RESULTS = Path(__file__).resolve().parent / "results"


def _keeps_clearance(grid, points_ras) -> np.ndarray:
    """Per point: inside the grid and the interpolated clearance at least the catheter radius."""
    inside = grid.contains_index(grid.ras_to_index_points(points_ras))
    return inside & (clearance_along(grid, points_ras) >= grid.catheter_radius_mm)


def brute_force_single_arc(grid, entry_cell, target_cell, kappa_max, theta_levels, planes, step_mm=0.5):
    """Whether any straight line or single arc entry -> target with curvature <= kappa_max keeps the
    clearance at samples every ``step_mm`` (RAS, through the grid's own affine)."""
    ndim = grid.ndim
    entry_ras = grid.index_to_ras_points(np.asarray(entry_cell, float)[None, :])[0]
    target_ras = grid.index_to_ras_points(np.asarray(target_cell, float)[None, :])[0]
    chord = target_ras - entry_ras
    distance = np.linalg.norm(chord)
    c = chord / distance
    if ndim == 2:
        # The map's plane: its two voxel axes in RAS.
        a0 = grid.index_to_ras[:3, 0] / np.linalg.norm(grid.index_to_ras[:3, 0])
        normal = np.cross(a0, grid.index_to_ras[:3, 1])
        normals = [np.cross(normal / np.linalg.norm(normal), c)]
        normals.append(-normals[0])
    else:
        helper = np.eye(3)[np.argmin(np.abs(c))]
        u = np.cross(c, helper)
        u /= np.linalg.norm(u)
        v = np.cross(c, u)
        normals = [np.cos(p) * u + np.sin(p) * v for p in 2 * np.pi * np.arange(planes) / planes]
    theta_max = np.arcsin(min(1.0, kappa_max * distance / 2))
    count = max(2, int(np.ceil(distance / step_mm)) + 1)
    line = entry_ras + np.linspace(0, 1, count)[:, None] * chord
    if _keeps_clearance(grid, line).all():
        return True
    thetas = theta_max * np.arange(1, theta_levels + 1) / theta_levels if theta_max > 0 else []
    for theta in thetas:
        radius = distance / (2 * np.sin(theta))
        length = 2 * theta * radius
        count = max(2, int(np.ceil(length / step_mm)) + 1)
        s = np.linspace(0, length, count)
        batch = []
        for n in normals:
            t = np.cos(theta) * c - np.sin(theta) * n        # leaves away from n, bends back towards the chord
            b = np.sin(theta) * c + np.cos(theta) * n
            b = b - (b @ t) * t
            b /= np.linalg.norm(b)
            batch.append(entry_ras + np.outer(np.sin(s / radius) * radius, t)
                         + np.outer((1 - np.cos(s / radius)) * radius, b))
        valid = _keeps_clearance(grid, np.vstack(batch)).reshape(len(normals), count).all(axis=1)
        if valid.any():
            return True
    return False


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dims", default="3,2")
    parser.add_argument("--theta", type=int, default=120, help="brute force: heading angles up to the limit")
    parser.add_argument("--planes", type=int, default=180, help="brute force: bending planes (3D)")
    parser.add_argument("--planners", default="astar,arcs,lattice")
    args = parser.parse_args()
    kappa = default_device().kappa_max_per_mm
    planners = [name for name in args.planners.split(",") if name in PLANNERS]
    out = {"kappa_max_per_mm": kappa, "theta_levels": args.theta, "planes": args.planes, "dims": {}}
    for dim in (int(d) for d in args.dims.split(",")):
        config = protocol.EvaluationConfig(dim=dim)
        made = {name: make_planner(name) for name in planners}
        rows = []
        brute_s = 0.0
        for fold in range(1, 8):
            grid = protocol.fold_grid(fold, config)
            for pair, (entry, target) in enumerate(protocol.draw_pairs(grid, 20, config.seed + fold)):
                row = {"fold": fold, "pair": pair, "entry_cell": list(entry), "target_cell": list(target)}
                started = time.perf_counter()
                row["brute_force_single_arc"] = brute_force_single_arc(grid, entry, target, kappa, args.theta,
                                                                       args.planes)
                brute_s += time.perf_counter() - started
                for name, planner in made.items():
                    measured = plan_and_measure(planner, PlanningProblem(grid, entry, target, seed=pair))
                    row[name] = {"success": measured.result.success, "status": measured.result.status.value,
                                 "time_s": measured.result.time_s,
                                 "length_mm": measured.metrics.length_mm if measured.metrics else None}
                rows.append(row)
        brute = {(r["fold"], r["pair"]) for r in rows if r["brute_force_single_arc"]}
        summary = {"pairs": len(rows), "brute_force_single_arc": len(brute), "brute_force_s": brute_s}
        for name in planners:
            solved = {(r["fold"], r["pair"]) for r in rows if r[name]["success"]}
            times = np.array([r[name]["time_s"] for r in rows])
            summary[name] = {"solved": len(solved), "median_ms": 1000 * float(np.median(times)),
                             "p90_ms": 1000 * float(np.percentile(times, 90)),
                             "misses_brute_force": sorted(list(k) for k in brute - solved)}
        for name in planners:
            if name != "astar" and "astar" in planners:
                summary[name]["time_ratio_to_astar"] = summary[name]["median_ms"] / summary["astar"]["median_ms"]
        out["dims"][str(dim)] = {"summary": summary, "rows": rows}
        print(f"{dim}D: {json.dumps(summary)}", flush=True)
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "bench_curvature_planners.json").write_text(json.dumps(out, indent=1), encoding="utf-8")


if __name__ == "__main__":
    main()
