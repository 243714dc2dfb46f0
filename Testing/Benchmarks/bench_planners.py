"""Benchmark: our A* and RRT* against scikit-image and OMPL on cohort maps, side by side in one run.

    .venv/bin/pip install -e '.[bench]'
    .venv/bin/python Testing/Benchmarks/bench_planners.py [--pairs 20] [--budget-2d 0.5] [--budget-3d 1.0]
                                                          [--maps 256x256,128x128x128,256x256x256] [--out FILE.json]

Maps (a cohort patient's grid, thalamus target): the central coronal 2D map of the 1 mm grid
(256^2), the 2 mm grid (128^3) and the 1 mm grid (256^3). Pairs: entries drawn from the entry
region and targets from the target region, joined through free space, the same for every planner.

* A* vs scikit-image ``MCP_Geometric`` (what ``route_through_array`` runs), fully connected with the
  grid spacing: time ratio ours/skimage (median over pairs) and the largest relative cost difference.
* RRT* vs OMPL ``RRTstar`` at the same wall-time budget: cost ratio ours/OMPL (median over pairs both
  solved) and success rates. OMPL runs as a user would set it up: a Python validity callback on the
  same occupancy and OMPL's discrete motion validator at half-voxel resolution. ``RRTConnect`` and
  ``BITstar`` are extra reference points. Every OMPL path is re-checked at voxel resolution.

Targets: A* at least as fast as scikit-image on every map; our RRT* cost within 5 % of OMPL's.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from CatheterRLPlannerLib.anatomy import cohort
from CatheterRLPlannerLib.anatomy.grid import GridConfig, TargetSpec, build_grid
from CatheterRLPlannerLib.evaluation.protocol import draw_pairs
from CatheterRLPlannerLib.io_utils import write_json_atomic
from CatheterRLPlannerLib.planning import PlanningProblem, make_planner
from CatheterRLPlannerLib.space.gridgraph import padded_free_grid
from CatheterRLPlannerLib.space.validity import segment_free


def build_maps(patient_id: int, wanted: list[str]) -> dict:
    patient = cohort.get_patient(patient_id, "full")
    maps = {}
    target = TargetSpec(name=patient.default_target)
    if {"256x256", "256x256x256"} & set(wanted):
        grid_1mm = build_grid(patient.t1, patient.tof, str(patient.cst_label), target, GridConfig(spacing_mm=1.0),
                              structures_file=patient.structures)
        if "256x256" in wanted:
            maps["256x256"] = cohort.map2d_through_target(grid_1mm)
        if "256x256x256" in wanted:
            maps["256x256x256"] = grid_1mm
    if "128x128x128" in wanted:
        maps["128x128x128"] = build_grid(patient.t1, patient.tof, str(patient.cst_label), target,
                                         GridConfig(spacing_mm=2.0), structures_file=patient.structures)
    return {name: maps[name] for name in wanted}


def skimage_cost(grid, start, goal) -> tuple[float, float]:
    from skimage.graph import MCP_Geometric

    started = time.perf_counter()
    costs = np.where(grid.free, 1.0, np.inf)
    mcp = MCP_Geometric(costs, fully_connected=True, sampling=tuple(float(s) for s in grid.spacing_mm))
    cumulative, _ = mcp.find_costs([start], [goal])
    mcp.traceback(goal)
    return float(cumulative[goal]), time.perf_counter() - started


class OmplSetup:
    """OMPL planners over the same occupancy, in grid-local millimetres like our RRT*."""

    def __init__(self, grid):
        from ompl import base as ob

        self.grid = grid
        self.ndim = grid.ndim
        self.spacing = grid.spacing_mm
        self.free = grid.free
        space = ob.RealVectorStateSpace(self.ndim)
        bounds = ob.RealVectorBounds(self.ndim)
        for axis in range(self.ndim):
            bounds.setLow(axis, -0.5 * float(self.spacing[axis]))
            bounds.setHigh(axis, (grid.shape[axis] - 0.5) * float(self.spacing[axis]))
        space.setBounds(bounds)
        self.space = space
        self.ob = ob

    def plan(self, planner_name: str, start, goal, budget_s: float) -> dict:
        from ompl import geometric as og

        ob = self.ob
        si = ob.SpaceInformation(self.space)
        free, spacing, shape, ndim = self.free, self.spacing, self.grid.shape, self.ndim

        def valid(state) -> bool:
            cell = tuple(int(np.floor(state[a] / spacing[a] + 0.5)) for a in range(ndim))
            return all(0 <= c < n for c, n in zip(cell, shape)) and bool(free[cell])

        si.setStateValidityChecker(valid)
        # Half a voxel, as a fraction of the space's extent (OMPL's unit for this setting).
        si.setStateValidityCheckingResolution(0.5 * float(spacing.min()) / self.space.getMaximumExtent())
        si.setup()
        pdef = ob.ProblemDefinition(si)
        start_state, goal_state = self.space.allocState(), self.space.allocState()
        for axis in range(ndim):
            start_state[axis] = float(start[axis] * spacing[axis])
            goal_state[axis] = float(goal[axis] * spacing[axis])
        pdef.setStartAndGoalStates(start_state, goal_state, 1e-6)
        pdef.setOptimizationObjective(ob.PathLengthOptimizationObjective(si))
        planner = getattr(og, planner_name)(si)
        planner.setProblemDefinition(pdef)
        planner.setup()
        started = time.perf_counter()
        planner.solve(budget_s)
        elapsed = time.perf_counter() - started
        if not pdef.hasExactSolution():
            return {"success": False, "time_s": elapsed}
        path = pdef.getSolutionPath()
        waypoints = np.array([[path.getState(i)[a] / spacing[a] for a in range(ndim)]
                              for i in range(path.getStateCount())])
        return {"success": True, "time_s": elapsed, "cost_mm": float(path.length()),
                "voxel_exact_free": voxel_exact_free(self.grid, waypoints)}


def voxel_exact_free(grid, waypoints_ijk) -> bool:
    flat, strides, _ = padded_free_grid(grid)
    return all(segment_free(flat, strides, np.asarray(a, float), np.asarray(b, float))
               for a, b in zip(waypoints_ijk[:-1], waypoints_ijk[1:]))


def median(values):
    values = [v for v in values if v is not None and np.isfinite(v)]
    return float(statistics.median(values)) if values else None


def bench_map(name: str, grid, pairs, budget_s: float, ompl_planners: list[str]) -> dict:
    from ompl import util as ou  # noqa: F401  (imported for its side effect of loading the bindings)

    astar = make_planner("astar", corner_cutting=True)     # the graph MCP searches (no box rule), for equal costs
    rrtstar = make_planner("rrtstar")
    ompl = OmplSetup(grid)
    rows = []
    for index, (start, goal) in enumerate(pairs):
        row = {"pair": index, "start": list(start), "goal": list(goal)}
        ours = astar.solve(PlanningProblem(grid, start, goal))
        reference_cost, reference_time = skimage_cost(grid, start, goal)
        row["astar"] = {"success": ours.success, "time_s": ours.time_s, "cost_mm": ours.stats.get("cost_mm"),
                        "expansions": ours.stats["expansions"]}
        row["skimage_mcp"] = {"time_s": reference_time, "cost_mm": reference_cost}
        result = rrtstar.solve(PlanningProblem(grid, start, goal, budget_s=budget_s, seed=index))
        row["rrtstar"] = {"success": result.success, "time_s": result.time_s, "cost_mm": result.stats.get("cost_mm"),
                          "iterations": result.stats["iterations"]}
        for planner_name in ompl_planners:
            row[f"ompl_{planner_name}"] = ompl.plan(planner_name, start, goal, budget_s)
        rows.append(row)
        print(f"  {name} pair {index + 1}/{len(pairs)}: A* {ours.time_s * 1000:.0f} ms vs MCP "
              f"{reference_time * 1000:.0f} ms; RRT* {row['rrtstar'].get('cost_mm') or float('nan'):.1f} mm vs OMPL "
              f"{row.get('ompl_RRTstar', {}).get('cost_mm') or float('nan'):.1f} mm", file=sys.stderr, flush=True)

    def rate(key):
        return sum(1 for r in rows if r[key]["success"]) / len(rows)

    both = [r for r in rows if r["rrtstar"]["success"] and r.get("ompl_RRTstar", {}).get("success")]
    summary = {
        "map": name, "shape": list(grid.shape), "spacing_mm": [float(s) for s in grid.spacing_mm], "pairs": len(rows),
        "budget_s": budget_s,
        "astar_time_s_median": median([r["astar"]["time_s"] for r in rows]),
        "skimage_time_s_median": median([r["skimage_mcp"]["time_s"] for r in rows]),
        "astar_over_skimage_time_ratio_median": median([r["astar"]["time_s"] / r["skimage_mcp"]["time_s"] for r in rows]),
        "astar_slower_than_skimage_pairs": sum(1 for r in rows if r["astar"]["time_s"] > r["skimage_mcp"]["time_s"]),
        "astar_max_relative_cost_difference": max(
            abs(r["astar"]["cost_mm"] - r["skimage_mcp"]["cost_mm"]) / r["skimage_mcp"]["cost_mm"]
            for r in rows if r["astar"]["success"]),
        "rrtstar_success_rate": rate("rrtstar"),
        "rrtstar_cost_mm_median": median([r["rrtstar"]["cost_mm"] for r in rows]),
        "rrtstar_iterations_median": median([r["rrtstar"]["iterations"] for r in rows]),
        "rrtstar_over_ompl_cost_ratio_median": median([r["rrtstar"]["cost_mm"] / r["ompl_RRTstar"]["cost_mm"]
                                                      for r in both]) if both else None,
        "rrtstar_over_ompl_cost_ratio_max": max((r["rrtstar"]["cost_mm"] / r["ompl_RRTstar"]["cost_mm"] for r in both),
                                                default=None),
    }
    for planner_name in ompl_planners:
        key = f"ompl_{planner_name}"
        summary[f"{key}_success_rate"] = rate(key)
        summary[f"{key}_cost_mm_median"] = median([r[key].get("cost_mm") for r in rows])
        solved = [r for r in rows if r[key]["success"]]
        summary[f"{key}_voxel_exact_free_rate"] = (sum(1 for r in solved if r[key]["voxel_exact_free"]) / len(solved)
                                                   if solved else None)
    return {"summary": summary, "pairs": rows}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=20)
    parser.add_argument("--patient", type=int, default=2)
    parser.add_argument("--budget-2d", type=float, default=0.5)
    parser.add_argument("--budget-3d", type=float, default=1.0)
    parser.add_argument("--maps", default="256x256,128x128x128,256x256x256")
    parser.add_argument("--ompl", default="RRTstar,RRTConnect,BITstar")
    parser.add_argument("--out", default="bench_planners.json")
    args = parser.parse_args()
    from ompl import util as ou
    ou.RNG.setSeed(0)

    # Compile the numba kernels before anything is timed.
    wanted = args.maps.split(",")
    maps = build_maps(args.patient, wanted)
    first = next(iter(maps.values()))
    warm_pairs = draw_pairs(first, 1, 99)
    make_planner("astar").solve(PlanningProblem(first, *warm_pairs[0]))
    make_planner("rrtstar").solve(PlanningProblem(first, *warm_pairs[0], max_iterations=50))

    results = {}
    for name, grid in maps.items():
        pairs = draw_pairs(grid, args.pairs, seed=2020)
        budget = args.budget_2d if grid.ndim == 2 else args.budget_3d
        results[name] = bench_map(name, grid, pairs, budget, args.ompl.split(","))
    write_json_atomic(args.out, results)

    header = (f"{'map':<12} {'A* ms':>8} {'MCP ms':>8} {'A*/MCP':>7} {'cost diff':>9} | {'budget':>6} "
              f"{'RRT* ok':>7} {'OMPL ok':>7} {'RRT*/OMPL':>9} {'RRT* mm':>8} {'OMPL mm':>8} {'RRTC mm':>8} "
              f"{'BIT* mm':>8} {'OMPL vox-free':>13}")
    print(header)
    for name, result in results.items():
        s = result["summary"]
        fmt = lambda v, spec: format(v, spec) if v is not None else "-"
        print(f"{name:<12} {s['astar_time_s_median'] * 1000:8.1f} {s['skimage_time_s_median'] * 1000:8.1f} "
              f"{s['astar_over_skimage_time_ratio_median']:7.3f} {s['astar_max_relative_cost_difference']:9.1e} | "
              f"{s['budget_s']:6.2f} {s['rrtstar_success_rate']:7.0%} {fmt(s.get('ompl_RRTstar_success_rate'), '7.0%')} "
              f"{fmt(s['rrtstar_over_ompl_cost_ratio_median'], '9.3f')} {fmt(s['rrtstar_cost_mm_median'], '8.1f')} "
              f"{fmt(s.get('ompl_RRTstar_cost_mm_median'), '8.1f')} {fmt(s.get('ompl_RRTConnect_cost_mm_median'), '8.1f')} "
              f"{fmt(s.get('ompl_BITstar_cost_mm_median'), '8.1f')} "
              f"{fmt(s.get('ompl_RRTstar_voxel_exact_free_rate'), '13.0%')}")
    print(json.dumps({name: result["summary"] for name, result in results.items()}, indent=2))


if __name__ == "__main__":
    main()
