"""``catheter-rl-planner grid``: the occupancy grid from images (or a cohort patient)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from ..errors import PlannerInputError
from .common import ExamplesFormatter, float_list


def add_parser(sub) -> None:
    p = sub.add_parser("grid", help="build the occupancy grid from T1, ToF and CST images",
                       description="Build the 3D occupancy grid (and optionally the 2D map) from anatomy.",
                       epilog="examples:\n  catheter-rl-planner grid --t1 t1.nii.gz --tof tof.nii.gz --cst cst.trk --target 15,-15,13,5 --out grid\n  catheter-rl-planner grid --patient 7 --spacing 2 --out grid7          # a cohort patient\n  catheter-rl-planner grid ... --avoid aseg.nii.gz:4,43@2 --entry-zone 30,20,60,15 --out grid",
                       formatter_class=ExamplesFormatter)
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
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..anatomy import cohort
    from ..anatomy.build import GridConfig, build_grid, parse_target
    from ..anatomy.grid_io import save_grid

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
        from ..anatomy.readers import read_image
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
    from ..anatomy.structures import DEFAULT_MARGIN_MM, parse_avoid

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
                        entry_zone=float_list(args.entry_zone, 4, "--entry-zone") if args.entry_zone else None)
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

