"""The main job: the whole pipeline on the shipped patient with the shipped models.

``catheter-rl-planner demo [--out DIR]`` builds patient 7's grids from its images (the patient the
shipped models never saw) for the device, plans entry/target pairs with GA3C, A*, RRT* and the
curvature-constrained arcs and lattice planners in 2D and 3D, and writes grids, Markups curves,
pictures and a report, ready to load in Slicer. Every reached path is drawn (feasible or not); the
report says which are feasible.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from .anatomy import cohort
from .anatomy.build import GridConfig, TargetSpec, build_grid
from .anatomy.grid_io import save_grid
from .device import Device, default_device
from .evaluation.protocol import EvaluationConfig, json_summary, run_evaluation, write_outputs
from .io_utils import check_output_folder, output_folder, write_json_atomic
from .markups import curve_markup, write_markups
from .accessibility import start_access_map
from .style import PLANNER_LABELS, planner_color

DEMO_PATIENT = 7
DEMO_PLANNERS = ("ga3c", "astar", "rrtstar", "arcs", "lattice")
# The demo's oracle budget per pair: the evaluation's 10 s would make a first demo wait for minutes.
DEMO_ORACLE_BUDGET_S = 2.0


def run_demo(out_dir: str | Path, pairs: int = 5, progress=None, device: Device | None = None) -> dict:
    """The whole pipeline on the demo patient for ``device`` (default: the default preset) into
    ``out_dir``, which is replaced whole at the end (an interrupted demo leaves the earlier one as it was)."""
    final = check_output_folder(out_dir)
    device = device if device is not None else default_device()
    with output_folder(final, {"command": "demo", "pairs": pairs, "device": device.name}) as work:
        summary = _run_demo(work, pairs, progress, device)
        # Paths name the folder the run ends up in, not the one it was written in.
        def moved(path):
            return str(final / Path(path).relative_to(work)) if path and Path(path).is_relative_to(work) else path

        summary["pictures"] = [moved(p) for p in summary["pictures"]]
        summary["slicer_scene"] = moved(summary["slicer_scene"])
        write_json_atomic(work / "summary.json", summary)
    return summary


def _run_demo(out_dir: Path, pairs: int, progress, device: Device) -> dict:
    started = time.perf_counter()
    patient = cohort.get_patient(DEMO_PATIENT, "reduced")
    grid3d = build_grid(patient.t1, patient.tof, str(patient.cst_streamlines), TargetSpec(name=patient.default_target),
                        GridConfig(spacing_mm=2.0, catheter_diameter_mm=device.diameter_mm),
                        structures_file=patient.structures)
    grid2d = cohort.map2d_through_target(grid3d)
    save_grid(grid3d, out_dir / "grid_3d")
    save_grid(grid2d, out_dir / "grid_2d")
    results, configs = {}, {}
    for dim, grid in ((2, grid2d), (3, grid3d)):
        configs[dim] = EvaluationConfig(dim=dim, pairs=pairs, folds=(DEMO_PATIENT,), planners=DEMO_PLANNERS,
                                        rrtstar_budget_s=0.5 if dim == 2 else 1.0, device=device,
                                        oracle_budget_s=DEMO_ORACLE_BUDGET_S)
        results[dim] = run_evaluation(configs[dim], progress=progress, grids={DEMO_PATIENT: grid})
    # The access map's workers run while this process writes and draws the plans: the plan times
    # above were measured before they started, on a quiet machine.
    pending_access = start_access_map(grid3d, _first_target_cell(results[3]), device=device)
    try:
        for dim, result in results.items():
            write_outputs(result, configs[dim], out_dir)
            write_trajectories(result, dim, out_dir / "trajectories")
        summary = {f"{dim}d": json_summary(result) for dim, result in results.items()}
        summary["pictures"] = render_pictures(grid3d, results[3], out_dir)
        summary["steering"] = write_steering(results[3], device, out_dir)
        access = pending_access.result()
    finally:
        pending_access.cancel()
    access_surface, summary["access"] = write_access_map(grid3d, access, out_dir / "access")
    summary["pictures"] += [str(Path("access") / name) for name in summary["access"].get("pictures", [])]
    summary["slicer_scene"] = write_slicer_scene(patient, grid3d, results[3], out_dir / "slicer_scene",
                                                 access_surface)
    summary["wall_time_s"] = round(time.perf_counter() - started, 1)
    summary["patient"] = DEMO_PATIENT
    summary["device"] = device.to_dict()
    write_json_atomic(out_dir / "summary.json", summary)
    return summary


def _trajectories(result: dict, pair: int | None = None) -> dict:
    paths: dict = {}
    for record in result["records"]:
        if record["reached"] and (pair is None or record["pair"] == pair):
            paths.setdefault(record["planner"], []).append(np.asarray(record["trajectory_ras"]))
    return paths


def render_pictures(grid, result: dict, out_dir: Path) -> list[str]:
    """The paper's Fig. 7: whole-brain sagittal and coronal views of every pair's paths, and the
    close-up of pair 0 that the evaluation's report has already drawn (``write_outputs``)."""
    from .render import render_scene

    pictures = []
    first = _trajectories(result, pair=0)
    entry = next(iter(first.values()))[0][0] if first else None
    target = next(iter(first.values()))[0][-1] if first else None
    for view in ("sagittal", "coronal"):
        path = out_dir / f"render_3d_{view}.png"
        render_scene(grid, _trajectories(result), path, view, entries_ras=None if entry is None else [entry],
                     target_ras=target)
        pictures.append(path.name)
    closeup = out_dir / f"render_3d_patient{DEMO_PATIENT}_closeup.png"
    if closeup.exists():
        pictures.append(closeup.name)
    return pictures


def _first_target_cell(result: dict) -> tuple:
    return tuple(next(r for r in result["records"] if r["pair"] == 0)["target_cell"])


def write_trajectories(result: dict, dim: int, folder: Path) -> None:
    """Every reached path as a Markups curve (``<dim>d_pair<k>_<planner>[_infeasible].mrk.json``)."""
    for record in result["records"]:
        if record["reached"]:
            name = f"{dim}d_pair{record['pair']}_{record['planner']}"
            if not record["success"]:
                name += "_infeasible"
            write_markups(folder / f"{name}.mrk.json",
                          [curve_markup(record["trajectory_ras"], name, planner_color(record["planner"]),
                                        {"length": (record["length_mm"], "mm"),
                                         "curvature max": (record["max_curvature_per_mm"], "mm-1"),
                                         "clearance min": (record["min_clearance_mm"], "mm")})])


def write_access_map(grid, access, folder: Path):
    """The accessibility map ``access`` (of pair 0's target): volumes, surface model, pictures.
    Returns (the surface, its summary)."""
    from .accessibility import write_access_outputs
    from .render import render_access_map

    target_ras = grid.index_to_ras_points(np.asarray(access.target_cell, float)[None])[0]
    pictures = [f"access_{view}.png" for view in ("axial", "sagittal")]
    summary = {**access.summary(), "target_ras": target_ras.tolist(), "pictures": pictures}
    surface = write_access_outputs(grid, access, folder, summary)
    for view, name in zip(("axial", "sagittal"), pictures):
        render_access_map(surface, folder / name, target_ras, view)
    return surface, summary


def write_steering(result: dict, device: Device, out_dir: Path) -> str | None:
    """Device commands of pair 0's feasible lattice (or first feasible) path."""
    from .steering import steering_plan

    feasible = [r for r in result["records"] if r["pair"] == 0 and r["success"]]
    if not feasible:
        return None
    record = next((r for r in feasible if r["planner"] == "lattice"), feasible[0])
    path = out_dir / f"steering_3d_pair0_{record['planner']}.json"
    write_json_atomic(path, steering_plan(np.asarray(record["trajectory_ras"], float), device))
    return path.name


def write_slicer_scene(patient, grid, result: dict, folder: Path, access_surface=None) -> str | None:
    """A Slicer scene (.mrml with .nrrd, .seg.nrrd, .mrk.json, .tsv) written by the scene writer beside
    the core (``CatheterRLPlannerMRML``) through Slicer's MRML (the slicer-core wheel outside desktop
    Slicer). Returns None, with the reason printed, when Slicer's MRML cannot load here."""
    try:
        from CatheterRLPlannerMRML import write_result_scene
    except ImportError as error:
        print(f"demo: Slicer's MRML cannot load here ({error}); no Slicer scene written", flush=True)
        return None
    # The curves are the measured trajectories, as the module's plan() draws them.
    trajectories = [(f"{r['planner']} pair {r['pair'] + 1}", r["planner"], np.asarray(r["trajectory_ras"], float))
                    for r in result["records"] if r["reached"]]
    return write_result_scene(str(folder / "CatheterRLPlanner_demo.mrml"), patient.t1, grid, trajectories,
                              result["records"], access_surface=access_surface)


def summary_table(summary: dict) -> str:
    lines = [f"{'map':<4} {'planner':<7} {'reached':>8} {'feasible':>9} {'time median':>12} {'smoothness':>11}"]
    for dim in ("2d", "3d"):
        for name, entry in summary[dim].items():
            if name == "oracle":
                continue
            time_text = f"{entry['time_s_median'] * 1000:.1f} ms" if entry["time_s_median"] is not None else "-"
            smooth = f"{entry['smoothness_median']:.2f}" if entry["smoothness_median"] is not None else "-"
            lines.append(f"{dim.upper():<4} {PLANNER_LABELS.get(name, name):<7} {entry['reached_rate']:>8.0%} "
                         f"{entry['feasible_rate']:>9.0%} {time_text:>12} {smooth:>11}")
        oracle = summary[dim].get("oracle")
        if oracle:
            lines.append(f"{dim.upper():<4} oracle: {oracle['solvable']} of {oracle['pairs']} pairs have a feasible path, "
                         f"{oracle['unsolvable_proven']} proven to have none, {oracle['unknown']} unknown")
    return "\n".join(lines)
