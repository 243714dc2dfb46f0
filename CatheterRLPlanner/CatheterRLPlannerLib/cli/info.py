"""``catheter-rl-planner info``: where a plan may start and end."""

from __future__ import annotations

import argparse
import json

from ..errors import PlannerInputError
from .common import ExamplesFormatter, ras_text


def add_parser(sub) -> None:
    p = sub.add_parser("info", help="list a grid's target and valid entries, or a cohort patient's named targets",
                       description="Where a plan may start and end: a grid's target point, its entry region (size, "
                                   "extent, rules) and spread-out entry points ready for 'plan --entry'; or the "
                                   "named targets of a cohort patient, ready for 'grid --target'.",
                       epilog="examples:\n  catheter-rl-planner info --grid grid7\n"
                              "  catheter-rl-planner info --patient 7",
                       formatter_class=ExamplesFormatter)
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--grid", help="grid folder written by 'catheter-rl-planner grid'")
    source.add_argument("--patient", type=int, help="a cohort patient (1-7): its named target structures")
    p.add_argument("--resolution", choices=("full", "reduced"), default="full",
                   help="the cohort's resolution, with --patient (default full)")
    p.add_argument("--entries", type=int, default=8, help="how many spread-out entry points to list (default 8)")
    p.add_argument("--json", action="store_true", help="print the listing as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if not 1 <= args.entries <= 1000:
        raise PlannerInputError(f"--entries must be in [1, 1000], got {args.entries}")
    if args.patient is not None:
        from ..anatomy import cohort
        from ..anatomy.build import load_structures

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
            print(f"  {name:<16} centre RAS {ras_text(item['centre_ras'])}  "
                  f"radius {item['radius_mm']:.1f} mm")
        return 0
    from ..anatomy.grid_io import load_grid
    from ..anatomy.regions import region_summary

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
    print("target: " + (f"RAS {ras_text(point)} ({listing['target_voxels']} voxels; "
                        f"{listing['target_description']}); plan and access use it without --target" if point
                        else "none (give plan --target R,A,S)"))
    if listing["structures"]:
        print("named structures (plan/access --target NAME): " + ", ".join(
            f"{name} RAS {ras_text(item['centre_ras'])}" for name, item in listing["structures"].items()))
    rules = listing["entry_rules"]
    where = [f"above the brain centroid + {rules['min_height_above_centroid_mm']:g} mm"
             if rules.get("min_height_above_centroid_mm") is not None else "the whole outer surface"]
    if rules.get("hemisphere"):
        where.append(f"the {rules['hemisphere']} hemisphere")
    if rules.get("zone"):
        zone = rules["zone"]
        where.append(f"within {zone['radius_mm']:g} mm of RAS {ras_text(zone['centre_ras'])}")
    print(f"entry region: {listing['entry_voxels']} voxels on the convexity, " + ", ".join(where))
    if listing["entry_voxels"]:
        low, high = listing["entry_bounds_ras"]
        print(f"  RAS extent {ras_text(low)} to {ras_text(high)}")
        print("  spread-out entries (paste into plan --entry):")
        for item in listing["entry_examples"]:
            distance = item.get("distance_to_target_mm")
            print(f"    {ras_text(item['entry_ras'])}" +
                  (f"   {distance:.1f} mm straight to the target" if distance is not None else ""))
    return 0

