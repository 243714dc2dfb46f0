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

``--curvature-peers`` runs the curvature-bounded comparison instead, on the leave-one-out pairs of
the evaluation protocol (7 patients x ``--pairs``, 2 mm cohort grids, the default device), side by
side in one run: our ``arcs``, ``lattice``, A* and RRT* against OMPL on curvature-bounded spaces
with the same point rule and the same budget:

* 2D: ``DubinsStateSpace`` (turning radius 1 / kappa_max) with ``RRTstar``, ``RRTConnect`` and
  ``KPIECE1`` (range 20 mm); 16 start states at the entry, every 22.5 degrees (the same free entry
  heading as ours), and the target at 16 headings as goal states, within 1 mm; states checked every
  1 mm along motions;
* 3D: OMPL's Python bindings cannot set a ``VanaOwenStateSpace`` position, so the control-based
  ``KPIECE1`` and ``RRT`` on an SE(3) state (the 2.x bindings give ``SST`` no constructor), with a
  Python state propagator that advances the tip along arcs of curvature <= kappa_max (controls:
  curvature and bending direction; 2-20 steps of 1 mm), 25 start headings (the chord and two rings
  of 12 at 15 and 30 degrees around it), and a
  goal region of 5 mm around the target (a control planner cannot steer onto a point; at 2 mm it
  found no path in 3 s on an empty map). The distance by which its path misses the target is
  reported (``end_miss_mm``).

Every OMPL path is measured with our metrics (feasible = clearance and curvature); a success is a
feasible path that OMPL reports as exact. Reported: success, time to the first solution, length.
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


# The control planner's goal region: it cannot steer onto a point, only into a ball around it.
CONTROL_GOAL_MM = 5.0


def _ompl_curvature_plan(grid, checker, entry_mm, target_mm, kappa, planner_name, budget_s):
    """One OMPL plan on a curvature-bounded space (see the module docstring); the path in RAS or None."""
    import math

    from ompl import base as ob, control as oc, geometric as og

    from CatheterRLPlannerLib.space.curves import point_valid_mm

    free, clearance, spacing, radius = checker.free, checker.clearance, checker.spacing, checker.radius_mm

    def valid_xyz(x, y, z):
        return bool(point_valid_mm(free, clearance, spacing, radius, x, y, z))

    extent = np.asarray(grid.shape, float) * checker.spacing[:grid.ndim]

    class TargetRegion(ob.GoalRegion):
        def __init__(self, si, threshold):
            super().__init__(si)
            self.setThreshold(threshold)

        def distanceGoal(self, state):
            z = state.getZ() if grid.ndim == 3 else 0.0
            return math.dist((state.getX(), state.getY(), z), tuple(target_mm))

    started = time.perf_counter()
    if grid.ndim == 2:
        space = ob.DubinsStateSpace(1.0 / kappa, False)
        bounds = ob.RealVectorBounds(2)
        for axis in range(2):
            bounds.setLow(axis, 0.0)
            bounds.setHigh(axis, float(extent[axis]))
        space.setBounds(bounds)
        si = ob.SpaceInformation(space)
        si.setStateValidityChecker(lambda state: valid_xyz(state.getX(), state.getY(), 0.0))
        # 1 mm between checked states: at 0.5 mm OMPL's rewiring spent its budget in the Python callback.
        si.setStateValidityCheckingResolution(1.0 / space.getMaximumExtent())
        si.setup()
        pdef = ob.ProblemDefinition(si)
        for k in range(16):
            start = space.allocState()
            start.setX(float(entry_mm[0])); start.setY(float(entry_mm[1])); start.setYaw(-math.pi + k * math.pi / 8)
            pdef.addStartState(start)
        # The target at 16 headings (sampleable, so the planners can aim at it), within 1 mm.
        goal = ob.GoalStates(si)
        for k in range(16):
            state = space.allocState()
            state.setX(float(target_mm[0])); state.setY(float(target_mm[1])); state.setYaw(-math.pi + k * math.pi / 8)
            goal.addState(state)
        goal.setThreshold(1.0)
        pdef.setGoal(goal)
        pdef.setOptimizationObjective(ob.PathLengthOptimizationObjective(si))
        planner = getattr(og, planner_name)(si)
        if hasattr(planner, "setRange"):
            planner.setRange(20.0)
        planner.setProblemDefinition(pdef)
        planner.setup()
        status = planner.solve(budget_s)
        elapsed = time.perf_counter() - started
        if not pdef.hasExactSolution():
            return None, elapsed, str(status)
        path = pdef.getSolutionPath()
        path.interpolate(max(2, int(path.length() / 0.5) + 1))
        points = np.array([[path.getState(i).getX(), path.getState(i).getY(), 0.0] for i in range(path.getStateCount())])
        return checker.mm_to_ras(points), elapsed, str(status)
    space = ob.SE3StateSpace()
    bounds = ob.RealVectorBounds(3)
    for axis in range(3):
        bounds.setLow(axis, 0.0)
        bounds.setHigh(axis, float(extent[axis]))
    space.setBounds(bounds)
    controls = oc.RealVectorControlSpace(space, 2)
    control_bounds = ob.RealVectorBounds(2)
    control_bounds.setLow(0, 0.0); control_bounds.setHigh(0, float(kappa))
    control_bounds.setLow(1, -math.pi); control_bounds.setHigh(1, math.pi)
    controls.setBounds(control_bounds)
    si = oc.SpaceInformation(space, controls)
    si.setStateValidityChecker(lambda state: valid_xyz(state.getX(), state.getY(), state.getZ()))

    def propagate(start, control, duration, result):
        # The tip's frame: heading = the rotation's x axis; the bend turns towards cos(phi) y + sin(phi) z.
        q = start.rotation()
        rotation = _quaternion_matrix(q.w, q.x, q.y, q.z)
        heading, side, up = rotation[:, 0], rotation[:, 1], rotation[:, 2]
        k, phi = control[0], control[1]
        bend = math.cos(phi) * side + math.sin(phi) * up
        s = duration              # 1 mm of arc per unit of duration
        position = np.array([start.getX(), start.getY(), start.getZ()])
        if k < 1e-12:
            position = position + heading * s
            new_rotation = rotation
        else:
            position = position + heading * math.sin(k * s) / k + bend * (1 - math.cos(k * s)) / k
            axis = np.cross(heading, bend)
            new_rotation = _axis_angle_matrix(axis, k * s) @ rotation
        result.setXYZ(float(position[0]), float(position[1]), float(position[2]))
        w, x, y, z = _matrix_quaternion(new_rotation)
        r = result.rotation()
        r.w, r.x, r.y, r.z = w, x, y, z

    si.setStatePropagator(propagate)
    si.setPropagationStepSize(1.0)
    si.setMinMaxControlDuration(2, 20)
    si.setup()
    pdef = ob.ProblemDefinition(si)
    chord = np.asarray(target_mm) - np.asarray(entry_mm)
    # 25 start headings: the chord and two rings of 12 at 15 and 30 degrees around it.
    frame = _frame_towards(chord)
    headings = [frame[:, 0]] + [np.cos(a) * frame[:, 0] + np.sin(a) * (np.cos(b) * frame[:, 1] + np.sin(b) * frame[:, 2])
                                for a in np.radians([15.0, 30.0]) for b in 2 * np.pi * np.arange(12) / 12]
    for heading in headings:
        start = space.allocState()
        start.setXYZ(*(float(v) for v in entry_mm))
        w, x, y, z = _matrix_quaternion(_frame_towards(heading))
        r = start.rotation()
        r.w, r.x, r.y, r.z = w, x, y, z
        pdef.addStartState(start)
    pdef.setGoal(TargetRegion(si, CONTROL_GOAL_MM))
    planner = getattr(oc, planner_name)(si)
    planner.setProblemDefinition(pdef)
    planner.setup()
    status = planner.solve(ob.timedPlannerTerminationCondition(budget_s))
    elapsed = time.perf_counter() - started
    if not pdef.hasExactSolution():
        return None, elapsed, str(status)
    path = pdef.getSolutionPath().asGeometric()
    points = np.array([[path.getState(i).getX(), path.getState(i).getY(), path.getState(i).getZ()]
                       for i in range(path.getStateCount())])
    return checker.mm_to_ras(points), elapsed, str(status)


def _quaternion_matrix(w, x, y, z):
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _matrix_quaternion(m):
    w = np.sqrt(max(0.0, 1 + m[0, 0] + m[1, 1] + m[2, 2])) / 2
    x = np.copysign(np.sqrt(max(0.0, 1 + m[0, 0] - m[1, 1] - m[2, 2])) / 2, m[2, 1] - m[1, 2])
    y = np.copysign(np.sqrt(max(0.0, 1 - m[0, 0] + m[1, 1] - m[2, 2])) / 2, m[0, 2] - m[2, 0])
    z = np.copysign(np.sqrt(max(0.0, 1 - m[0, 0] - m[1, 1] + m[2, 2])) / 2, m[1, 0] - m[0, 1])
    norm = np.sqrt(w * w + x * x + y * y + z * z)
    return float(w / norm), float(x / norm), float(y / norm), float(z / norm)


def _axis_angle_matrix(axis, angle):
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


def _frame_towards(direction):
    heading = direction / np.linalg.norm(direction)
    helper = np.eye(3)[np.argmin(np.abs(heading))]
    side = np.cross(heading, helper)
    side /= np.linalg.norm(side)
    return np.stack([heading, side, np.cross(heading, side)], axis=1)


def curvature_peers(pairs_per_patient: int, budget_s: float, out_path: str, dims=(2, 3)) -> dict:
    """The ``--curvature-peers`` comparison (see the module docstring)."""
    from ompl import util as ou

    from CatheterRLPlannerLib.device import default_device
    from CatheterRLPlannerLib.evaluation import protocol
    from CatheterRLPlannerLib.planning.measure import plan_and_measure
    from CatheterRLPlannerLib.space.curves import CurveChecker
    from CatheterRLPlannerLib.trajectory import trajectory_metrics

    ou.RNG.setSeed(0)
    device = default_device()
    kappa = device.kappa_max_per_mm
    results = {}
    for dim in dims:
        config = protocol.EvaluationConfig(dim=dim, pairs=pairs_per_patient)
        ours = {name: make_planner(name) for name in ("arcs", "lattice", "astar", "rrtstar")}
        peers = ("RRTstar", "RRTConnect", "KPIECE1") if dim == 2 else ("KPIECE1", "RRT")
        rows = []
        for fold in range(1, 8):
            grid = protocol.fold_grid(fold, config)
            checker = CurveChecker(grid)
            for pair, (entry, target) in enumerate(draw_pairs(grid, pairs_per_patient, config.seed + fold)):
                row = {"fold": fold, "pair": pair}
                for name, planner in ours.items():
                    measured = plan_and_measure(planner, PlanningProblem(grid, entry, target, budget_s=budget_s,
                                                                         seed=pair, device=device))
                    row[name] = {"success": measured.result.success, "reached": measured.reached,
                                 "time_s": measured.result.time_s,
                                 "length_mm": measured.metrics.length_mm if measured.metrics else None}
                for peer in peers:
                    points, elapsed, status = _ompl_curvature_plan(grid, checker, checker.cell_to_mm(entry),
                                                                   checker.cell_to_mm(target), kappa, peer, budget_s)
                    entry_row = {"success": False, "reached": points is not None, "time_s": elapsed, "status": status,
                                 "length_mm": None}
                    if points is not None:
                        metrics = trajectory_metrics(points, grid, kappa)
                        entry_row.update(success=metrics.feasible, length_mm=metrics.length_mm,
                                         end_miss_mm=float(np.linalg.norm(points[-1] - grid.index_to_ras_points(
                                             np.asarray(target, float)[None])[0])))
                    row[f"ompl_{peer}"] = entry_row
                rows.append(row)
                print(f"{dim}D fold {fold} pair {pair}: " + ", ".join(
                    f"{k} {'ok' if v['success'] else '-'}" for k, v in row.items() if isinstance(v, dict)),
                    file=sys.stderr, flush=True)
        summary = {}
        for key in [k for k in rows[0] if isinstance(rows[0][k], dict)]:
            solved = [r[key] for r in rows if r[key]["success"]]
            summary[key] = {"success": len(solved), "reached": sum(r[key]["reached"] for r in rows), "pairs": len(rows),
                            "time_s_median_of_successes": statistics.median([v["time_s"] for v in solved]) if solved else None,
                            "time_s_median": statistics.median([r[key]["time_s"] for r in rows]),
                            "length_mm_median_of_successes": statistics.median([v["length_mm"] for v in solved]) if solved else None}
        results[f"{dim}d"] = {"summary": summary, "rows": rows, "budget_s": budget_s}
        print(f"{dim}D: {json.dumps(summary)}", flush=True)
    write_json_atomic(out_path, results)
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=20)
    parser.add_argument("--patient", type=int, default=2)
    parser.add_argument("--budget-2d", type=float, default=0.5)
    parser.add_argument("--budget-3d", type=float, default=1.0)
    parser.add_argument("--maps", default="256x256,128x128x128,256x256x256")
    parser.add_argument("--ompl", default="RRTstar,RRTConnect,BITstar")
    parser.add_argument("--out", default="bench_planners.json")
    parser.add_argument("--curvature-peers", action="store_true",
                        help="the curvature-bounded comparison on the leave-one-out pairs (see above)")
    parser.add_argument("--dims", default="2,3", help="with --curvature-peers: the dimensions")
    args = parser.parse_args()
    if args.curvature_peers:
        curvature_peers(args.pairs, args.budget_3d, args.out, tuple(int(d) for d in args.dims.split(",")))
        return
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
