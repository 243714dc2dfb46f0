"""``catheter-rl-planner access``: every entry of a grid scored for one target."""

from __future__ import annotations

import argparse
import json

from ..errors import PlannerInputError
from .common import ExamplesFormatter, ProgressLine, add_device_arguments, device_from_args, float_list, grid_target, ras_text


def add_parser(sub) -> None:
    p = sub.add_parser("access", help="score every entry candidate of a grid for one target",
                       description="Where to enter: plan from every entry candidate of the grid's entry region to "
                                   "one target with the arcs planner and write the accessibility map.",
                       epilog="example:\n  catheter-rl-planner access --grid grid --out access     # the grid's own target",
                       formatter_class=ExamplesFormatter)
    p.add_argument("--grid", required=True, help="grid folder written by 'catheter-rl-planner grid'")
    p.add_argument("--target", help="target point R,A,S in mm, or a structure named in the grid (info --grid lists "
                                    "them; default: the grid's target region)")
    add_device_arguments(p, "override the catheter's outer diameter, mm (default: the grid's)")
    p.add_argument("--fallback", choices=("lattice", "ga3c"), help="also try this planner where arcs finds no "
                                                                    "feasible path (default: none; see the README)")
    p.add_argument("--workers", type=int, help="worker processes (default: the thread policy's free cores)")
    p.add_argument("--out", required=True, help="output folder: access.nrrd, access_length_mm.nrrd, access.vtk, "
                                                "access.json")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..anatomy.grid_io import load_grid
    from ..io_utils import check_output_folder, output_folder
    from ..accessibility import access_map, write_access_outputs

    if args.target is not None and "," in args.target:
        float_list(args.target, 3, "--target")          # a malformed point is refused before the grid is read
    if args.workers is not None and not 1 <= args.workers <= 64:
        raise PlannerInputError(f"--workers must be in [1, 64], got {args.workers}")
    out = check_output_folder(args.out)
    grid = load_grid(args.grid)
    target = grid_target(grid, args.target)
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
                print(f"  {ras_text(item['entry_ras'])}   clearance min {item['min_clearance_mm']:.2f}"
                      f" / mean {item['mean_clearance_mm']:.2f} mm, length {item['length_mm']:.1f} mm")
    return 0

