"""Command line: ``catheter-rl-planner <command> ...``.

Bad input prints one line, ``error: <what is wrong and what to do>``, and exits with code 2.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Callable, Sequence

from . import __version__
from .errors import PlannerInputError

EXIT_BAD_INPUT = 2


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2, as for every other bad input
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message}\n")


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
                       description="Build the 3D occupancy grid (and optionally the 2D map) from anatomy.")
    src = p.add_argument_group("inputs (either --t1/--tof or --patient)")
    src.add_argument("--t1", help="T1 image (NIfTI, NRRD, MHA, or a DICOM series folder)")
    src.add_argument("--tof", help="time-of-flight angiogram")
    src.add_argument("--cst", help="CST: label map, Slicer .seg.nrrd, or streamlines (.trk/.tck/.vtk/.vtp)")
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
        candidate = Path(args.t1).parent / "structures.json"
        structures_file = candidate if candidate.exists() else None
    target = parse_target(target_text, structures_file) if target_text else None
    config = GridConfig(spacing_mm=args.spacing, extent_mm=args.extent, catheter_diameter_mm=args.catheter_diameter,
                        t1_threshold=args.t1_threshold, tof_threshold=args.tof_threshold,
                        cst_tube_radius_mm=args.cst_radius)
    started = time.perf_counter()
    grid = build_grid(t1, tof, cst, target, config, structures_file=structures_file)
    build_s = time.perf_counter() - started
    summary = save_grid(grid, args.out)
    if args.map2d:
        summary["map2d"] = save_grid(grid.slice2d("coronal"), Path(args.out) / "map2d")
    summary["build_time_s"] = round(build_s, 3)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        counts = summary["voxel_counts"]
        print(f"grid {tuple(summary['shape'])} at {summary['spacing_mm'][0]:g} mm written to {args.out} "
              f"in {build_s:.1f} s: {counts['free']} free voxels, vessels {counts['vessels']}, CST {counts['cst']}, "
              f"entry {counts['entry']}, target {counts['target']}")
    return 0


# --------------------------------------------------------------------------------------------
# cohort
# --------------------------------------------------------------------------------------------
def _add_cohort_parser(sub) -> None:
    p = sub.add_parser("cohort", help="generate the default patient cohort's images",
                       description="Write patients' T1, ToF, CST (label and streamlines) and targets.")
    p.add_argument("--patients", default="1-7", help="patient ids, for example '1-7' or '1,3' (default 1-7)")
    p.add_argument("--resolution", choices=("full", "reduced"), default="full")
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


COMMANDS: list[Callable] = [_add_grid_parser, _add_cohort_parser]


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="catheter-rl-planner",
                     description="Steerable-catheter path planning for keyhole neurosurgery (GA3C, A*, RRT*).")
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for add in COMMANDS:
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except PlannerInputError as error:
        print(f"catheter-rl-planner {args.command}: error: {error}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as error:  # an unwritable output folder, a full disk: the user's to fix
        print(f"catheter-rl-planner {args.command}: error: {error.strerror or error}: "
              f"{error.filename or ''}".rstrip(": "), file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print(f"catheter-rl-planner {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
