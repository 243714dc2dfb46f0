"""Command line: ``catheter-rl-planner <command> ...``.

Bad input prints one line, ``error: <what is wrong and what to do>``, and exits with code 2.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
from pathlib import Path
from typing import Callable, Sequence

from . import __version__
from .errors import InputReadError, PlannerInputError, TrainingFailedError
from .options import CONVERSIONS as CONVERSION_CHOICES, DEFAULT_CONVERSION

EXIT_BAD_INPUT = 2
MAX_BATCH_PAIRS = 1_000_000          # plan --pairs


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2, as for every other bad input
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message}\n")


class _ExamplesFormatter(argparse.HelpFormatter):
    """Wraps a description; keeps a text of several lines (the examples) as written."""

    def _fill_text(self, text, width, indent):
        if "\n" in text:
            return "".join(indent + line for line in text.splitlines(keepends=True))
        return super()._fill_text(text, width, indent)


def _ras(point) -> str:
    """An RAS point as the command line takes it back: 'R,A,S' to 0.1 mm."""
    return ",".join(f"{round(float(v), 1) + 0.0:.1f}" for v in point)      # + 0.0: no "-0.0"


def _float_list(text: str, count: int, what: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise PlannerInputError(f"{what} must be {count} comma-separated numbers, got '{text}'") from None
    if len(values) != count:
        raise PlannerInputError(f"{what} must be {count} comma-separated numbers, got '{text}'")
    return values


# --------------------------------------------------------------------------------------------
# grid
# --------------------------------------------------------------------------------------------
def _add_grid_parser(sub) -> None:
    p = sub.add_parser("grid", help="build the occupancy grid from T1, ToF and CST images",
                       description="Build the 3D occupancy grid (and optionally the 2D map) from anatomy.",
                       epilog="examples:\n  catheter-rl-planner grid --t1 t1.nii.gz --tof tof.nii.gz --cst cst.trk --target 15,-15,13,5 --out grid\n  catheter-rl-planner grid --patient 7 --spacing 2 --out grid7          # a cohort patient\n  catheter-rl-planner grid ... --avoid aseg.nii.gz:4,43@2 --entry-zone 30,20,60,15 --out grid",
                       formatter_class=_ExamplesFormatter)
    src = p.add_argument_group("inputs (either --t1/--tof or --patient)")
    src.add_argument("--t1", help="T1 image (NIfTI, NRRD, MHA, or a DICOM series folder)")
    src.add_argument("--tof", help="time-of-flight angiogram")
    src.add_argument("--cst", help="CST: label map, Slicer .seg.nrrd, or streamlines (.trk/.tck/.vtk/.vtp)")
    src.add_argument("--t1-series", metavar="UID", help="the series to read when --t1 is a DICOM folder of several")
    src.add_argument("--tof-series", metavar="UID", help="the series to read when --tof is a DICOM folder of several")
    src.add_argument("--patient", type=int, help="use patient N of the default cohort (generated on first use)")
    src.add_argument("--resolution", choices=("full", "reduced"), default="full",
                     help="cohort resolution for --patient (default: full)")
    p.add_argument("--target", help="target region: LABEL_FILE[:VALUE], 'R,A,S[,RADIUS_MM]', or a structure name "
                                    "listed in structures.json beside the T1")
    p.add_argument("--tof-threshold", type=float, help="ToF vessel threshold (default: automatic)")
    p.add_argument("--t1-threshold", type=float, help="T1 brain threshold (default: Otsu)")
    p.add_argument("--spacing", type=float, default=1.0, help="grid spacing in mm (default 1)")
    p.add_argument("--extent", type=float, default=256.0, help="grid cube edge in mm (default 256)")
    p.add_argument("--catheter-diameter", type=float, default=2.5, help="catheter outer diameter in mm (default 2.5)")
    p.add_argument("--cst-radius", type=float, default=2.0, help="tube radius for CST streamlines, mm (default 2)")
    nogo = p.add_argument_group("no-go anatomy and safety margins")
    nogo.add_argument("--no-ventricles", action="store_true", help="do not segment the ventricles from the T1 as a "
                      "no-go structure")
    nogo.add_argument("--no-sulci", action="store_true", help="do not segment sulcal CSF from the T1 as a no-go "
                      "structure")
    nogo.add_argument("--allow-midline", action="store_true", help="let paths cross the brain's mid-sagittal plane "
                      "(by default a no-go slab, and entries lie on the target's side)")
    nogo.add_argument("--avoid", action="append", default=[], metavar="FILE[:LABELS][@MARGIN_MM]",
                      help="a no-go structure of your own: the voxels of LABELS (values of a label map such as "
                      "FreeSurfer's aseg, e.g. aseg.nii.gz:4,43, or segment names of a Slicer .seg.nrrd) or every "
                      "non-zero voxel; repeatable")
    nogo.add_argument("--margin", type=float, default=None, metavar="MM",
                      help="safety margin beyond the catheter radius for every no-go structure (default 1 mm; the "
                      "brain boundary, which the catheter enters through, has none)")
    nogo.add_argument("--structure-margin", action="append", default=[], metavar="NAME=MM",
                      help="margin of one structure (vessels, cst, ventricles, sulci, midline, avoid); repeatable")
    p.add_argument("--entry-zone", metavar="R,A,S,RADIUS_MM", help="entries only within this sphere, for example a "
                   "planned burr-hole site (default: the whole convexity on the target's side)")
    p.add_argument("--map2d", action="store_true", help="also write the central coronal 2D map to OUT/map2d")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--json", action="store_true", help="print the grid summary as JSON")
    p.set_defaults(func=_run_grid)


def _run_grid(args: argparse.Namespace) -> int:
    from .anatomy import cohort
    from .anatomy.grid import GridConfig, build_grid, parse_target, save_grid

    structures_file = None
    if args.patient is not None:
        if args.t1 or args.tof:
            raise PlannerInputError("give either --patient or --t1/--tof, not both")
        patient = cohort.get_patient(args.patient, args.resolution)
        t1, tof = patient.t1, patient.tof
        cst = args.cst or str(patient.cst_streamlines)
        structures_file = patient.structures
        target_text = args.target or patient.default_target
    else:
        if not args.t1 or not args.tof:
            raise PlannerInputError("--t1 and --tof are required (or use --patient N)")
        t1, tof, cst, target_text = args.t1, args.tof, args.cst, args.target
        from .anatomy.readers import read_image
        for role, series in (("t1", args.t1_series), ("tof", args.tof_series)):
            if series is not None:
                if not Path(getattr(args, role)).is_dir():
                    raise PlannerInputError(f"--{role}-series names a DICOM series, but --{role} is not a folder")
                image = read_image(getattr(args, role), role.upper() if role == "t1" else "ToF", series=series)
                image.SetMetaData("CatheterRLPlanner_Source", getattr(args, role))
                if role == "t1":
                    t1 = image
                else:
                    tof = image
        candidate = Path(args.t1).parent / "structures.json"
        structures_file = candidate if candidate.exists() else None
    target = parse_target(target_text, structures_file) if target_text else None
    from .anatomy.structures import DEFAULT_MARGIN_MM, parse_avoid

    avoid = tuple(parse_avoid(text) for text in args.avoid)
    out_dir = Path(args.out).resolve()
    for flag, value in (("--t1", args.t1), ("--tof", args.tof), ("--cst", cst),
                        ("--target", target and target.label_path),
                        *(("--avoid", spec.path) for spec in avoid)):
        if value and (out_dir == Path(value).resolve() or out_dir in Path(value).resolve().parents):
            raise PlannerInputError(f"{flag} '{value}' is inside --out '{args.out}', which is replaced whole: write "
                                    "the grid to another folder")

    margins = {}
    for item in args.structure_margin:
        name, _, value = item.partition("=")
        try:
            margins[name.strip()] = float(value)
        except ValueError:
            raise PlannerInputError(f"--structure-margin '{item}' is not NAME=MM") from None
    config = GridConfig(spacing_mm=args.spacing, extent_mm=args.extent, catheter_diameter_mm=args.catheter_diameter,
                        t1_threshold=args.t1_threshold, tof_threshold=args.tof_threshold,
                        cst_tube_radius_mm=args.cst_radius, ventricles=not args.no_ventricles, sulci=not args.no_sulci,
                        midline=not args.allow_midline,
                        margin_mm=DEFAULT_MARGIN_MM if args.margin is None else args.margin, margins_mm=margins,
                        avoid=avoid,
                        entry_zone=_float_list(args.entry_zone, 4, "--entry-zone") if args.entry_zone else None)
    started = time.perf_counter()
    grid = build_grid(t1, tof, cst, target, config, structures_file=structures_file)
    build_s = time.perf_counter() - started
    summary = save_grid(grid, args.out)
    if args.map2d:
        summary["map2d"] = save_grid(grid.slice2d("coronal"), Path(args.out) / "map2d")
    summary["build_time_s"] = round(build_s, 3)
    if summary.get("warning"):
        print(f"catheter-rl-planner grid: warning: {summary['warning']}", file=sys.stderr)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        counts = summary["voxel_counts"]
        structures = ", ".join(f"{name} {counts[name]}" for name in ("vessels", "cst", "ventricles", "sulci", "midline",
                                                                      "avoid") if name in counts)
        print(f"grid {tuple(summary['shape'])} at {summary['spacing_mm'][0]:g} mm written to {args.out} "
              f"in {build_s:.1f} s: {counts['free']} free voxels; {structures}; entry {counts['entry']}, "
              f"target {counts['target']}")
    return 0


# --------------------------------------------------------------------------------------------
# cohort
# --------------------------------------------------------------------------------------------
def _add_cohort_parser(sub) -> None:
    p = sub.add_parser("cohort", help="generate the default patient cohort's images",
                       description="Write patients' T1, ToF, CST (label and streamlines) and targets.",
                       epilog="example:\n  catheter-rl-planner cohort --patients 1-7 --out cohort",
                       formatter_class=_ExamplesFormatter)
    p.add_argument("--patients", default="1-7", help="patient ids, for example '1-7' or '1,3' (default 1-7)")
    p.add_argument("--resolution", choices=("full", "reduced"), default="full",
                   help="full: 1 mm images (the default); reduced: 2 mm, for quick tests")
    p.add_argument("--out", required=True, help="output folder (one subfolder per patient)")
    p.set_defaults(func=_run_cohort)


def parse_id_list(text: str) -> list[int]:
    ids: list[int] = []
    try:
        for part in text.split(","):
            if "-" in part:
                lo, hi = (int(v) for v in part.split("-"))
                ids.extend(range(lo, hi + 1))
            else:
                ids.append(int(part))
    except ValueError:
        raise PlannerInputError(f"patient ids must look like '1-7' or '1,3,5', got '{text}'") from None
    if not ids or min(ids) < 1:
        raise PlannerInputError(f"patient ids start at 1, got '{text}'")
    return ids


def _run_cohort(args: argparse.Namespace) -> int:
    from .anatomy import cohort

    for patient_id in parse_id_list(args.patients):
        started = time.perf_counter()
        files = cohort.generate_patient(patient_id, Path(args.out) / f"patient_{patient_id:02d}", args.resolution)
        print(f"patient {patient_id}: {files.directory} ({time.perf_counter() - started:.1f} s)")
    return 0



# --------------------------------------------------------------------------------------------
# plan
# --------------------------------------------------------------------------------------------
def _add_conversion_argument(p) -> None:
    p.add_argument("--conversion", choices=CONVERSION_CHOICES, default=DEFAULT_CONVERSION,
                   help=f"how a planner's path becomes a curve (default {DEFAULT_CONVERSION}; see the README)")


def _add_ga3c_arguments(p) -> None:
    p.add_argument("--ga3c-action-space", choices=("grid", "steer"),
                   help="which shipped GA3C models: 'steer' (bounded-curvature arcs; the default) or 'grid' "
                        "(the paper's cell moves); a --model file knows its own")
    p.add_argument("--ga3c-k", type=int, help="GA3C rollouts per plan (default: 64 steering, 8 grid)")
    p.add_argument("--ga3c-reversed", type=float,
                   help="fraction of the steering rollouts planned from the target back to the entry (default 0.5)")
    p.add_argument("--ga3c-no-reaim", action="store_true", default=None,
                   help="steering GA3C: where no rollout finds a path, do not search the insertions again "
                        "(the re-aimed insertions, see the README; for ablations)")
    p.add_argument("--ga3c-fallback", choices=("lattice", "astar"),
                   help="where GA3C's rollouts find no feasible path: plan with the lattice planner (or complete "
                        "cell-move rollouts with A*); the result says so")


def _add_device_arguments(p, diameter_help: str) -> None:
    p.add_argument("--device", help="the catheter: a preset (eden2020, the default; unc100; rigid) or a device "
                                    ".json file (see Resources/Devices)")
    p.add_argument("--kappa-max", type=float, help="override the device's curvature limit, 1/mm (eden2020: 0.014)")
    p.add_argument("--max-entry-angle", type=float, metavar="DEG", help="override the device's largest angle between "
                   "the insertion direction and the brain surface's inward normal (eden2020: none)")
    p.add_argument("--catheter-diameter", type=float, help=diameter_help)


def device_from_args(args: argparse.Namespace, grid_diameter_mm: float | None = None):
    """The device of ``--device``, ``--kappa-max`` and ``--catheter-diameter``. Without ``--device``
    it is the default preset with the grid's catheter diameter (the grid was built for a catheter)."""
    from .device import default_device, load_device

    device = load_device(args.device) if args.device else default_device(diameter_mm=grid_diameter_mm)
    return device.with_overrides(kappa_max_per_mm=args.kappa_max, diameter_mm=args.catheter_diameter,
                                 max_entry_angle_deg=getattr(args, "max_entry_angle", None))


def _add_plan_parser(sub) -> None:
    p = sub.add_parser("plan", help="plan one trajectory on a grid built by 'grid'",
                       description="Plan one entry-to-target trajectory and measure it.",
                       epilog="examples:\n  catheter-rl-planner info --grid grid                 # valid entries and the target\n  catheter-rl-planner plan --grid grid --entry 47.8,0,53.3 --out path.mrk.json --out-steering steer.json\n  catheter-rl-planner plan --grid grid --entry 47.8,0,53.3 --target 15.8,-16,13.3 --planner arcs --json\n  catheter-rl-planner plan --grid grid --pairs pairs.json --planner lattice",
                       formatter_class=_ExamplesFormatter)
    p.add_argument("--grid", required=True, help="grid folder written by 'catheter-rl-planner grid'")
    p.add_argument("--planner", default="lattice",
                   help="lattice (the default: curvature-constrained, complete at its resolution), arcs, ga3c, astar "
                        "or rrtstar")
    p.add_argument("--entry", help="entry point R,A,S in mm")
    p.add_argument("--target", help="target point R,A,S in mm, or a structure named in the grid (info --grid lists "
                                    "them; default: the grid's target region, its free voxel nearest the centroid)")
    p.add_argument("--entry-anywhere", action="store_true",
                   help="take the entry anywhere in free space, not only in the grid's entry region (the convexity "
                        "on the target's side): for research on phantoms and 2D maps")
    p.add_argument("--pairs", help="batch: a JSON list of {\"entry_ras\": [R, A, S], \"target_ras\": [R, A, S]}; "
                                   "prints a JSON list of results and the one preparation's prepare_s")
    p.add_argument("--strict", action="store_true",
                   help="with --pairs: refuse the whole batch when a pair is invalid (its point outside the grid, in "
                        "an obstacle or outside the entry region) instead of giving that pair its own status")
    p.add_argument("--budget-s", type=float, help="time budget in s (sampling planners; default 1)")
    p.add_argument("--iterations", type=int, help="iteration budget (sampling planners; deterministic with --seed)")
    p.add_argument("--seed", type=int, default=0, help="seed of the sampling planners and GA3C's rollouts (default 0)")
    p.add_argument("--objective", choices=("safest", "shortest"), default="safest",
                   help="curvature planners (lattice, arcs, ga3c): the path keeping the most clearance from the "
                   "no-go structures within 1.2 x the shortest length (safest, the default), or the shortest")
    p.add_argument("--clearance-weight", type=float, default=0.0, help="A*: weight of the clearance cost (default 0)")
    _add_device_arguments(p, "override the catheter's outer diameter, mm (default: the grid's; the grid's margin "
                             "is redone for another)")
    p.add_argument("--step-mm", type=float, default=None, help="trajectory sampling step, mm (default 1)")
    _add_conversion_argument(p)
    _add_ga3c_arguments(p)
    p.add_argument("--model", help="ga3c: model file (default: the shipped model of --ga3c-action-space)")
    p.add_argument("--out", help="write the trajectory as a Slicer Markups curve (.mrk.json)")
    p.add_argument("--out-steering", help="write the plan as device commands (.json: entry, insertion direction, "
                                          "segments of length, curvature and bending-plane angle)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=_run_plan)


def _run_plan(args: argparse.Namespace) -> int:
    from .anatomy.grid import load_grid
    from .markups import curve_markup, markups_text
    from .planning import PlanningProblem
    from .planning.measure import end_moves, plan_and_measure
    from .space.gridgraph import cells_connected
    from .style import planner_color
    from .trajectory import DEFAULT_STEP_MM

    if args.pairs is not None:
        return _run_plan_batch(args)
    if args.strict:
        raise PlannerInputError("--strict applies to a batch (--pairs)")
    if args.entry is None:
        raise PlannerInputError("give --entry (and --target, unless the grid has a target region), or --pairs FILE "
                                "for a batch; 'catheter-rl-planner info --grid DIR' lists valid entries")
    if args.out and not args.out.endswith(".mrk.json"):
        raise PlannerInputError(f"--out must end with .mrk.json, got '{args.out}'")
    if args.out_steering and not args.out_steering.endswith(".json"):
        raise PlannerInputError(f"--out-steering must end with .json, got '{args.out_steering}'")
    entry = _float_list(args.entry, 3, "--entry")
    _check_outputs_apart(args)
    planner = _planner_from_args(args)
    grid = load_grid(args.grid)
    target = _grid_target(grid, args.target)
    device = device_from_args(args, 2 * grid.catheter_radius_mm)
    grid = grid.with_catheter_radius(device.radius_mm)
    problem = PlanningProblem.from_ras(grid, entry, target, budget_s=args.budget_s, max_iterations=args.iterations,
                                       seed=args.seed, device=device, objective=args.objective,
                                       entry_region=not args.entry_anywhere)
    step_mm = args.step_mm if args.step_mm is not None else DEFAULT_STEP_MM
    measured = plan_and_measure(planner, problem, args.conversion, step_mm)
    result = measured.result
    if not measured.reached and cells_connected(grid, problem.start_cell, problem.goal_cell) is False:
        raise PlannerInputError("unreachable: no admissible path connects the entry to the target through free "
                                "space; move the entry or the target, or reduce the catheter diameter")
    payload = _plan_payload(measured, device, grid)
    payload["ends"] = ends = end_moves(problem, entry, target)
    moved = ", ".join(f"{role} {ends[role + '_moved_mm']:.2f} mm" for role in ("entry", "target")
                      if ends[role + "_moved_mm"] > 0.005)
    if result.success:
        points, metrics = measured.trajectory_ras, measured.metrics
        texts = {}
        if args.out:
            measurements = {"length": (metrics.length_mm, "mm"),
                            "curvature max": (metrics.max_curvature_per_mm, "mm-1"),
                            "clearance min": (metrics.min_clearance_mm, "mm"),
                            "entry moved": (ends["entry_moved_mm"], "mm"),
                            "target moved": (ends["target_moved_mm"], "mm")}
            description = f"ends moved onto voxel centres: {moved}" if moved else ""
            texts[args.out] = markups_text([curve_markup(points, f"{result.planner}-trajectory",
                                                         planner_color(result.planner), measurements, description)])
        if args.out_steering:
            from .steering import steering_plan

            texts[args.out_steering] = json.dumps(steering_plan(points, device, target), indent=2) + "\n"
        _write_together(texts)
    if args.json:
        print(json.dumps(payload, indent=2))
    elif result.success:
        print(f"{result.planner}: a feasible path for {device.name}, {payload['length_mm']:.1f} mm in "
              f"{result.time_s * 1000:.1f} ms, max curvature {payload['max_curvature_per_mm']:.4f}/mm (limit "
              f"{device.kappa_max_per_mm:g}), min clearance {payload['min_clearance_mm']:.2f} mm (radius "
              f"{device.radius_mm:g})" + (f"; ends moved onto voxel centres: {moved}" if moved else ""))
    else:
        print(f"{result.planner}: no feasible path ({result.reason})")
    return 0 if result.success else 1


def _check_outputs_apart(args: argparse.Namespace) -> None:
    """Refuse outputs that would overwrite the command's own inputs (the grid's files, the device or
    model file) or each other, before anything is planned."""
    outputs = {flag: Path(value).resolve() for flag, value in (("--out", args.out),
                                                                ("--out-steering", args.out_steering)) if value}
    if len(set(outputs.values())) < len(outputs):
        raise PlannerInputError("--out and --out-steering name the same file; give two files")
    grid_dir = Path(args.grid).resolve()
    inputs = {Path(value).resolve(): flag for flag, value in (("--device", args.device), ("--model", args.model))
              if value and Path(value).exists()}
    for flag, path in outputs.items():
        if grid_dir == path or grid_dir in path.parents:
            raise PlannerInputError(f"{flag} '{path}' is inside the grid folder '{grid_dir}'; write it elsewhere "
                                    "(the grid's files are checked against their manifest)")
        if path in inputs:
            raise PlannerInputError(f"{flag} '{path}' is the {inputs[path]} file this command reads; write it "
                                    "elsewhere")
        if path.is_dir():
            raise PlannerInputError(f"{flag} '{path}' is a folder; give a file name")


def _write_together(texts: dict) -> None:
    """Write every file or none: each is written beside its final name first, and the files are
    renamed into place only when all are written (a full disk leaves the earlier files as they were)."""
    import contextlib

    from .io_utils import atomic_path

    with contextlib.ExitStack() as stack:
        for path, text in texts.items():
            stack.enter_context(atomic_path(path)).write_text(text)


def _grid_target(grid, text: str | None = None) -> tuple[float, ...]:
    """``plan`` and ``access``'s target point: R,A,S; a structure named in the grid (its own target
    region's point when it is the grid's target, else the structure's centre); or, without
    ``--target``, the grid's own target point."""
    from .anatomy.regions import target_point_ras

    if text is not None and "," not in text:
        structures = grid.metadata.get("structures") or {}
        if text not in structures:
            known = ", ".join(sorted(structures)) or "none (the grid was built without a structures.json)"
            raise PlannerInputError(f"--target: '{text}' is neither R,A,S nor a structure of the grid; its structures "
                                    f"are {known}")
        grid_target = (grid.metadata.get("inputs") or {}).get("target")
        if grid_target != f"structure '{text}'":
            return tuple(float(v) for v in structures[text]["centre_ras"])
    elif text is not None:
        return tuple(_float_list(text, 3, "--target"))
    point = target_point_ras(grid)
    if point is None:
        raise PlannerInputError("the grid has no target region: give --target R,A,S (or build the grid with --target)")
    return tuple(float(v) for v in point)


def _plan_payload(measured, device, grid) -> dict:
    """``plan``'s JSON of one measured plan: status, reason, time, waypoints, stats and the summary
    metrics (None where the plan failed, with feasible and collision_free False)."""
    import numpy as np

    from .planning.measure import SUMMARY_METRICS
    from .trajectory import clearance_profile, profile_to_json

    result, record = measured.result, measured.record()
    trajectory = None if measured.trajectory_ras is None else np.round(measured.trajectory_ras, 4).tolist()
    payload = {"planner": result.planner, "success": result.success, "reached": measured.reached,
               "status": result.status.value, "reason": result.reason, "time_s": result.time_s,
               "device": device.to_dict(), "waypoints_ras": np.round(result.waypoints_ras, 4).tolist(),
               # The measured curve of a success; a reached but infeasible path only for display.
               "trajectory_ras": trajectory if result.success else None,
               "best_infeasible": trajectory if measured.reached and not result.success else None,
               "stats": result.stats, **{key: record.get(key) for key in SUMMARY_METRICS},
               "clearance_profile": (profile_to_json(clearance_profile(grid, measured.trajectory_ras))
                                     if measured.reached else None)}
    if not measured.reached:
        payload.update(feasible=False, collision_free=False)
    return payload


def _planner_from_args(args: argparse.Namespace):
    """The planner of ``plan``'s options (GA3C's options refused for the other planners)."""
    from .planning import make_planner

    options = {"clearance_weight": args.clearance_weight} if args.planner == "astar" else {}
    if args.planner == "ga3c":
        options = {"action_space": args.ga3c_action_space, "k": args.ga3c_k, "reversed_fraction": args.ga3c_reversed,
                   "fallback": args.ga3c_fallback, "model_path": args.model, "conversion": args.conversion,
                   "reaim_insertions": not args.ga3c_no_reaim}
    else:
        for flag, value in (("--model", args.model), ("--ga3c-k", args.ga3c_k), ("--ga3c-reversed", args.ga3c_reversed),
                            ("--ga3c-fallback", args.ga3c_fallback), ("--ga3c-action-space", args.ga3c_action_space),
                            ("--ga3c-no-reaim", args.ga3c_no_reaim)):
            if value is not None:
                raise PlannerInputError(f"{flag} is for the ga3c planner, not {args.planner}")
    return make_planner(args.planner, **options)


def _read_pairs(path_text: str) -> list[tuple[tuple[float, ...], tuple[float, ...]]]:
    """The batch file: a JSON list of {"entry_ras": [R, A, S], "target_ras": [R, A, S]}."""
    import math

    from .io_utils import read_json_file

    path = Path(path_text)
    payload = read_json_file(path, "--pairs")
    if not isinstance(payload, list) or not payload:
        raise PlannerInputError(f"--pairs '{path}' must hold a non-empty JSON list of pairs")
    if len(payload) > MAX_BATCH_PAIRS:
        raise PlannerInputError(f"--pairs '{path}' holds {len(payload):,} pairs; a batch may hold at most "
                                f"{MAX_BATCH_PAIRS:,}")
    pairs = []
    for index, item in enumerate(payload):
        points = []
        for key in ("entry_ras", "target_ras"):
            value = item.get(key) if isinstance(item, dict) else None
            if (not isinstance(value, list) or len(value) != 3
                    or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                               for v in value)):
                raise PlannerInputError(f"--pairs '{path}': pair {index} needs {key} as three finite numbers")
            points.append(tuple(float(v) for v in value))
        pairs.append((points[0], points[1]))
    return pairs


def _run_plan_batch(args: argparse.Namespace) -> int:
    """Every pair of the batch on one grid with one planner, prepared once."""
    from .anatomy.grid import load_grid
    from .planning import PlanningProblem
    from .planning.contract import PlanStatus, Stopwatch
    from .planning.measure import end_moves, plan_and_measure
    from .trajectory import DEFAULT_STEP_MM

    if args.entry is not None or args.target is not None or args.out or args.out_steering:
        raise PlannerInputError("--pairs plans a batch: it takes no --entry, --target, --out or --out-steering")
    pairs = _read_pairs(args.pairs)
    planner = _planner_from_args(args)
    grid = load_grid(args.grid)
    device = device_from_args(args, 2 * grid.catheter_radius_mm)
    grid = grid.with_catheter_radius(device.radius_mm)
    # Every point is checked before anything is planned; a bad pair gets its own status (OMPL's
    # INVALID_START / INVALID_GOAL) and reason, and the others are planned.
    problems = []
    for index, (entry, target) in enumerate(pairs):
        try:
            problem = PlanningProblem.from_ras(grid, entry, target, budget_s=args.budget_s,
                                               max_iterations=args.iterations, seed=args.seed + index, device=device,
                                               objective=args.objective, entry_region=not args.entry_anywhere)
            problem.validate()
            problems.append((problem, None))
        except PlannerInputError as error:
            role = getattr(error, "role", None)
            if role not in ("entry", "target"):
                raise
            if args.strict:
                raise PlannerInputError(f"--pairs: pair {index} is invalid ({error}); without --strict it gets "
                                        "its own status and the other pairs are planned") from None
            status = PlanStatus.INVALID_START if role == "entry" else PlanStatus.INVALID_GOAL
            problems.append((None, {"status": status.value, "reason": str(error)}))
    clock = Stopwatch()
    planner.prepare(grid)
    prepare_s = clock.elapsed_s
    step_mm = args.step_mm if args.step_mm is not None else DEFAULT_STEP_MM
    results = []
    for index, ((problem, invalid), (entry, target)) in enumerate(zip(problems, pairs)):
        if invalid is not None:
            results.append({"pair": index, "planner": planner.name, "success": False, "reached": False, **invalid,
                            "entry_ras": list(entry), "target_ras": list(target)})
            continue
        measured = plan_and_measure(planner, problem, args.conversion, step_mm)
        results.append({"pair": index, **_plan_payload(measured, device, grid), "ends": end_moves(problem, entry, target)})
    print(json.dumps({"planner": planner.name, "grid": str(args.grid), "prepare_s": prepare_s, "results": results},
                     indent=2))
    return 0 if all(r["success"] for r in results) else 1


# --------------------------------------------------------------------------------------------
# info
# --------------------------------------------------------------------------------------------
def _add_info_parser(sub) -> None:
    p = sub.add_parser("info", help="list a grid's target and valid entries, or a cohort patient's named targets",
                       description="Where a plan may start and end: a grid's target point, its entry region (size, "
                                   "extent, rules) and spread-out entry points ready for 'plan --entry'; or the "
                                   "named targets of a cohort patient, ready for 'grid --target'.",
                       epilog="examples:\n  catheter-rl-planner info --grid grid7\n"
                              "  catheter-rl-planner info --patient 7",
                       formatter_class=_ExamplesFormatter)
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--grid", help="grid folder written by 'catheter-rl-planner grid'")
    source.add_argument("--patient", type=int, help="a cohort patient (1-7): its named target structures")
    p.add_argument("--resolution", choices=("full", "reduced"), default="full",
                   help="the cohort's resolution, with --patient (default full)")
    p.add_argument("--entries", type=int, default=8, help="how many spread-out entry points to list (default 8)")
    p.add_argument("--json", action="store_true", help="print the listing as JSON")
    p.set_defaults(func=_run_info)


def _run_info(args: argparse.Namespace) -> int:
    if not 1 <= args.entries <= 1000:
        raise PlannerInputError(f"--entries must be in [1, 1000], got {args.entries}")
    if args.patient is not None:
        from .anatomy import cohort
        from .anatomy.grid import load_structures

        patient = cohort.get_patient(args.patient, args.resolution)
        structures = load_structures(patient.structures)
        listing = {"patient": args.patient, "default_target": patient.default_target,
                   "targets": {name: {"centre_ras": [round(float(v), 2) for v in item["centre_ras"]],
                                      "radius_mm": round(float(item["radius_mm"]), 2)}
                               for name, item in structures.items()}}
        if args.json:
            print(json.dumps(listing, indent=2))
            return 0
        print(f"patient {args.patient}: named targets for 'grid --patient {args.patient} --target NAME' "
              f"(default {patient.default_target})")
        for name, item in listing["targets"].items():
            print(f"  {name:<16} centre RAS {_ras(item['centre_ras'])}  "
                  f"radius {item['radius_mm']:.1f} mm")
        return 0
    from .anatomy.grid import load_grid
    from .anatomy.regions import region_summary

    grid = load_grid(args.grid)
    listing = {"grid": str(args.grid), "shape": list(grid.shape), "spacing_mm": [float(v) for v in grid.spacing_mm],
               "catheter_radius_mm": grid.catheter_radius_mm, "margins_mm": grid.margins_mm,
               "structures": grid.metadata.get("structures") or {}, **region_summary(grid, args.entries)}
    if args.json:
        print(json.dumps(listing, indent=2))
        return 0
    point = listing["target_ras"]
    print(f"grid {tuple(grid.shape)} at {grid.spacing_mm[0]:g} mm; catheter radius {grid.catheter_radius_mm:g} mm; "
          "margins " + ", ".join(f"{name} {value:g}" for name, value in grid.margins_mm.items()) + " mm")
    print("target: " + (f"RAS {_ras(point)} ({listing['target_voxels']} voxels; "
                        f"{listing['target_description']}); plan and access use it without --target" if point
                        else "none (give plan --target R,A,S)"))
    if listing["structures"]:
        print("named structures (plan/access --target NAME): " + ", ".join(
            f"{name} RAS {_ras(item['centre_ras'])}" for name, item in listing["structures"].items()))
    rules = listing["entry_rules"]
    where = [f"above the brain centroid + {rules['min_height_above_centroid_mm']:g} mm"
             if rules.get("min_height_above_centroid_mm") is not None else "the whole outer surface"]
    if rules.get("hemisphere"):
        where.append(f"the {rules['hemisphere']} hemisphere")
    if rules.get("zone"):
        zone = rules["zone"]
        where.append(f"within {zone['radius_mm']:g} mm of RAS {_ras(zone['centre_ras'])}")
    print(f"entry region: {listing['entry_voxels']} voxels on the convexity, " + ", ".join(where))
    if listing["entry_voxels"]:
        low, high = listing["entry_bounds_ras"]
        print(f"  RAS extent {_ras(low)} to {_ras(high)}")
        print("  spread-out entries (paste into plan --entry):")
        for item in listing["entry_examples"]:
            distance = item.get("distance_to_target_mm")
            print(f"    {_ras(item['entry_ras'])}" +
                  (f"   {distance:.1f} mm straight to the target" if distance is not None else ""))
    return 0


# --------------------------------------------------------------------------------------------
# access
# --------------------------------------------------------------------------------------------
def _add_access_parser(sub) -> None:
    p = sub.add_parser("access", help="score every entry candidate of a grid for one target",
                       description="Where to enter: plan from every entry candidate of the grid's entry region to "
                                   "one target with the arcs planner and write the accessibility map.",
                       epilog="example:\n  catheter-rl-planner access --grid grid --out access     # the grid's own target",
                       formatter_class=_ExamplesFormatter)
    p.add_argument("--grid", required=True, help="grid folder written by 'catheter-rl-planner grid'")
    p.add_argument("--target", help="target point R,A,S in mm, or a structure named in the grid (info --grid lists "
                                    "them; default: the grid's target region)")
    _add_device_arguments(p, "override the catheter's outer diameter, mm (default: the grid's)")
    p.add_argument("--fallback", choices=("lattice", "ga3c"), help="also try this planner where arcs finds no "
                                                                    "feasible path (default: none; see the README)")
    p.add_argument("--workers", type=int, help="worker processes (default: the thread policy's free cores)")
    p.add_argument("--out", required=True, help="output folder: access.nrrd, access_length_mm.nrrd, access.vtk, "
                                                "access.json")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=_run_access)


def _run_access(args: argparse.Namespace) -> int:
    from .anatomy.grid import load_grid
    from .io_utils import check_output_folder, output_folder
    from .planning.access import access_map, write_access_outputs

    if args.target is not None and "," in args.target:
        _float_list(args.target, 3, "--target")          # a malformed point is refused before the grid is read
    if args.workers is not None and not 1 <= args.workers <= 64:
        raise PlannerInputError(f"--workers must be in [1, 64], got {args.workers}")
    out = check_output_folder(args.out)
    grid = load_grid(args.grid)
    target = _grid_target(grid, args.target)
    if grid.ndim != 3:
        raise PlannerInputError("the accessibility map needs a 3D grid")
    device = device_from_args(args, 2 * grid.catheter_radius_mm)
    grid = grid.with_catheter_radius(device.radius_mm)
    target_cell = grid.ras_to_cell(target, "target")
    bar = ProgressLine(100, "access")
    state = {"shown": 0}

    def progress(done, total):
        while state["shown"] < int(100 * done / total):
            state["shown"] += 1
            bar.advance(f"{done}/{total} entries")

    result = access_map(grid, target_cell, device=device, fallback=args.fallback, workers=args.workers,
                        progress=progress)
    bar.close()
    summary = {"grid": str(args.grid), "target_ras": list(target), "device": device.to_dict(), **result.summary()}
    with output_folder(out, {"command": "access", "target_ras": list(target)}) as work:
        write_access_outputs(grid, result, work, summary)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(f"{summary['reachable']} of {summary['entries']} entry candidates reach the target with a feasible path "
              f"({result.time_s:.1f} s, {result.workers} worker{'s' if result.workers != 1 else ''}); written to {out}")
        if summary["best_entries"]:
            print("safest entries (no-go clearance beyond the margins: the largest minimum, then the largest mean; "
                  "paste into plan --entry):")
            for item in summary["best_entries"]:
                print(f"  {_ras(item['entry_ras'])}   clearance min {item['min_clearance_mm']:.2f}"
                      f" / mean {item['mean_clearance_mm']:.2f} mm, length {item['length_mm']:.1f} mm")
    return 0


# --------------------------------------------------------------------------------------------
# train
# --------------------------------------------------------------------------------------------
def _add_train_parser(sub) -> None:
    p = sub.add_parser("train", help="train a GA3C model",
                       description="Train a GA3C model; checkpoints, CSV and TensorBoard logs go to RUN_DIR.",
                       epilog="example:\n  catheter-rl-planner train --out run --max-minutes 60   (then --resume to continue)",
                       formatter_class=_ExamplesFormatter)
    p.add_argument("--config", help="training config (JSON, the fields of TrainConfig); default: the defaults")
    p.add_argument("--out", required=True, help="run folder")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    p.add_argument("--max-minutes", type=float, help="stop (with a checkpoint) after this many minutes")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    _add_ray_argument(p, "run the agents as Ray actors: on a local Ray instance, or on the cluster at ADDRESS "
                         "(auto, HOST:PORT or ray://HOST:PORT); the predictor and trainer stay in this process")
    p.set_defaults(func=_run_train)


def _add_ray_argument(p, help_text: str) -> None:
    p.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS", help=help_text)


def _run_train(args: argparse.Namespace) -> int:
    from .model.config import TrainConfig
    from .training.ga3c import GA3C

    run_dir = Path(args.out)
    if args.resume:
        config_path = Path(args.config) if args.config else run_dir / "config.json"
        config = TrainConfig.load(config_path)
    else:
        config = TrainConfig.load(args.config) if args.config else TrainConfig().validate()
    trainer = GA3C(config, run_dir, resume=args.resume, progress=not args.quiet, ray_address=args.ray)
    summary = trainer.train(max_seconds=args.max_minutes * 60 if args.max_minutes else None)
    print(json.dumps({k: v for k, v in summary.items()}, indent=2, default=float))
    return 0


# --------------------------------------------------------------------------------------------
# evaluate and demo
# --------------------------------------------------------------------------------------------
def _add_evaluate_parser(sub) -> None:
    p = sub.add_parser("evaluate", help="the paper's evaluation protocol on the cohort",
                       description="GA3C vs A* and RRT* on held-out patients: success, time, smoothness, "
                                   "Mann-Whitney U tests, box plots and a Markdown report.",
                       epilog="examples:\n  catheter-rl-planner evaluate --dim 3 --folds all --pairs 20 --out eval3d\n  catheter-rl-planner evaluate --dim 2 --folds 7 --planners arcs,lattice --objective shortest --out eval2d",
                       formatter_class=_ExamplesFormatter)
    p.add_argument("--dim", type=int, choices=(2, 3), required=True,
                   help="3: the 3D grids; 2: the coronal 2D maps through the target")
    p.add_argument("--model", help="GA3C model for the held-out patient (default: the shipped model)")
    p.add_argument("--model-dir", help="folder of per-fold models ga3c[_steer]_<dim>d_fold<N>.safetensors "
                                       "(default: the shipped leave-one-out models, Resources/Models/folds)")
    p.add_argument("--pairs", type=int, default=20, help="entry/target pairs per test patient (default 20)")
    p.add_argument("--folds", default="7", help="'all' (leave-one-out over the 7 patients) or patient ids, e.g. 7")
    p.add_argument("--planners", default="ga3c,astar,rrtstar,arcs,lattice",
                   help="planners to compare (default ga3c,astar,rrtstar,arcs,lattice); the lattice oracle always runs")
    _add_device_arguments(p, "override the device's outer diameter, mm (the cohort grids' margins are redone)")
    p.add_argument("--objective", choices=("safest", "shortest"), default="safest",
                   help="the curvature planners' objective (default safest); the oracle always finds the shortest")
    p.add_argument("--oracle-budget-s", type=float, default=10.0,
                   help="time budget of the lattice oracle per pair (default 10 s)")
    p.add_argument("--rrtstar-budget-s", type=float, default=1.0, help="RRT*'s time budget per pair, s (default 1)")
    _add_conversion_argument(p)
    _add_ga3c_arguments(p)
    p.add_argument("--out", required=True, help="output folder: report, records, figures (replaced whole; a folder "
                                                "holding anything but an earlier run is refused)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    _add_ray_argument(p, "evaluate each held-out patient as a Ray task: on a local Ray instance, or on the "
                         "cluster at ADDRESS (auto, HOST:PORT or ray://HOST:PORT)")
    p.set_defaults(func=_run_evaluate)


def _evaluation_config(args: argparse.Namespace):
    from .evaluation.protocol import EvaluationConfig
    from .model.config import COHORT_PATIENT_IDS
    from .model.model_io import fold_model_path

    folds = tuple(range(1, 8)) if args.folds == "all" else tuple(parse_id_list(args.folds))
    repeated = sorted({fold for fold in folds if folds.count(fold) > 1})
    if repeated:
        raise PlannerInputError(f"--folds names fold {repeated[0]} more than once; each fold is evaluated once")
    unknown = [fold for fold in folds if fold not in COHORT_PATIENT_IDS]
    if unknown:
        raise PlannerInputError(f"fold {unknown[0]} is no patient of the cohort; the folds are "
                                f"{COHORT_PATIENT_IDS[0]}-{COHORT_PATIENT_IDS[-1]}")
    model_paths = {}
    if args.model:
        if len(folds) != 1:
            raise PlannerInputError("--model serves one fold; use --model-dir for several folds")
        model_paths[folds[0]] = args.model
    if args.model_dir:
        if not Path(args.model_dir).is_dir():
            raise InputReadError(f"--model-dir '{args.model_dir}' is not a folder")
        for fold in folds:
            candidate = fold_model_path(args.dim, fold, args.model_dir, args.ga3c_action_space)
            if not candidate.exists() and "ga3c" in args.planners:
                raise InputReadError(f"--model-dir '{args.model_dir}' has no model for fold {fold} ({candidate.name}); "
                                     "every fold needs its own model")
            if candidate.exists():
                model_paths[fold] = str(candidate)
    planners = tuple(p.strip() for p in args.planners.split(",") if p.strip())
    from .planning.registry import planner_names
    unknown_planners = [name for name in planners if name not in planner_names()]
    if unknown_planners or not planners:
        raise PlannerInputError(f"unknown planner '{(unknown_planners or [''])[0]}' in --planners; choose from "
                                f"{', '.join(planner_names())}")
    if not (args.oracle_budget_s is not None and args.oracle_budget_s > 0 and args.oracle_budget_s < 3600):
        raise PlannerInputError(f"--oracle-budget-s must be in (0, 3600) s, got {args.oracle_budget_s}")
    return EvaluationConfig(device=device_from_args(args), oracle_budget_s=args.oracle_budget_s, dim=args.dim, pairs=args.pairs, folds=folds, planners=planners, model_paths=model_paths,
                            rrtstar_budget_s=args.rrtstar_budget_s, fallback=args.ga3c_fallback,
                            conversion=args.conversion, ga3c_action_space=args.ga3c_action_space,
                            ga3c_k=args.ga3c_k, ga3c_reversed_fraction=args.ga3c_reversed,
                            ga3c_reaim_insertions=not args.ga3c_no_reaim, objective=args.objective)


def _run_evaluate(args: argparse.Namespace) -> int:
    from .evaluation.protocol import json_summary, run_evaluation, write_outputs
    from .io_utils import check_output_folder, output_folder

    config = _evaluation_config(args)
    out = check_output_folder(args.out)           # before the run, not after it
    total = len(config.folds) * config.pairs * len(config.planners)
    bar = ProgressLine(total, "evaluate")
    result = run_evaluation(config, progress=lambda record: bar.advance(f"{record['planner']} fold {record['fold']}"),
                            ray_address=args.ray)
    bar.close()
    with output_folder(out, {"command": "evaluate", "dim": config.dim, "folds": list(config.folds),
                             "pairs": config.pairs}) as work:
        outputs = write_outputs(result, config, work)
    report = out / Path(outputs["report"]).name
    if args.json:
        print(json.dumps(json_summary(result), indent=2))
    else:
        print(f"report: {report}")
    return 0


def _add_demo_parser(sub) -> None:
    p = sub.add_parser("demo", help="the whole pipeline on the shipped patient with the shipped models",
                       description="Grids from the shipped patient (the MNI152 template's T1 and CST with synthetic vessels), plans with every planner on 2D and 3D pairs, the feasibility oracle, reports, pictures, Markups curves, an access map, a clearance profile, a steering file and a Slicer scene, all in one folder.",
                       epilog="example:\n  catheter-rl-planner demo --out demo-output",
                       formatter_class=_ExamplesFormatter)
    p.add_argument("--out", default="demo-output", help="output folder (default demo-output)")
    p.add_argument("--pairs", type=int, default=5, help="entry/target pairs per map (default 5)")
    _add_device_arguments(p, "override the device's outer diameter, mm (the demo's grids are built for it)")
    p.set_defaults(func=_run_demo)


def _run_demo(args: argparse.Namespace) -> int:
    from .demo import run_demo, summary_table

    from .demo import DEMO_PLANNERS

    device = device_from_args(args)
    bar = ProgressLine(2 * args.pairs * len(DEMO_PLANNERS), "demo")
    summary = run_demo(args.out, args.pairs, device=device, progress=lambda record: bar.advance(
        f"{record['planner']} pair {record['pair']}"))
    bar.close()
    print(summary_table(summary))
    print(f"written to {args.out} in {summary['wall_time_s']} s (report_2d.md, report_3d.md, trajectories/, grids)")
    return 0


class ProgressLine:
    """A one-line progress bar on stderr (no dependency)."""

    def __init__(self, total: int, label: str):
        self.total, self.done, self.label = max(1, total), 0, label
        self.started = time.perf_counter()
        self.tty = sys.stderr.isatty()

    def advance(self, note: str = "") -> None:
        self.done += 1
        fraction = self.done / self.total
        bar = "#" * int(30 * fraction)
        elapsed = time.perf_counter() - self.started
        line = f"{self.label} [{bar:<30}] {self.done}/{self.total} {elapsed:5.1f} s {note}"
        if self.tty:
            print("\r" + line[:110].ljust(110), end="", file=sys.stderr, flush=True)
        elif self.done == self.total or self.done % max(1, self.total // 10) == 0:
            print(line, file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.tty:
            print(file=sys.stderr)


COMMANDS: list[Callable] = [_add_grid_parser, _add_cohort_parser, _add_info_parser, _add_plan_parser, _add_access_parser,
                            _add_train_parser, _add_evaluate_parser, _add_demo_parser]


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="catheter-rl-planner",
                     description="Steerable-catheter path planning for keyhole neurosurgery (GA3C, A*, RRT*).")
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for add in COMMANDS:
        add(sub)
    return parser


POINT_FLAGS = ("--entry", "--target", "--entry-zone")


def _attach_negative_points(argv: list[str]) -> list[str]:
    """Let '--entry -12.5,3,4' through: argparse would take '-12.5,3,4' for an option."""
    joined: list[str] = []
    index = 0
    while index < len(argv):
        token = argv[index]
        if token in POINT_FLAGS and index + 1 < len(argv) and re.match(r"^-[\d.]", argv[index + 1]):
            joined.append(f"{token}={argv[index + 1]}")
            index += 2
            continue
        joined.append(token)
        index += 1
    return joined


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(_attach_negative_points(list(sys.argv[1:] if argv is None else argv)))
    try:
        if args.command in ("plan", "access", "evaluate", "demo"):
            from .threads import apply_thread_policy
            apply_thread_policy()
        return int(args.func(args) or 0)
    except PlannerInputError as error:
        print(f"catheter-rl-planner {args.command}: error: {error}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as error:  # an unwritable output folder, a full disk: the user's to fix
        print(f"catheter-rl-planner {args.command}: error: {error.strerror or error}: "
              f"{error.filename or ''}".rstrip(": "), file=sys.stderr)
        return EXIT_BAD_INPUT
    except TrainingFailedError as error:
        print(f"catheter-rl-planner {args.command}: error: {error}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"catheter-rl-planner {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
