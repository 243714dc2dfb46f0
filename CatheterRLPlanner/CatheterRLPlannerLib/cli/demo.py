"""``catheter-rl-planner demo``: the whole pipeline on the shipped patient."""

from __future__ import annotations

import argparse

from .common import ExamplesFormatter, ProgressLine, add_device_arguments, device_from_args


def add_parser(sub) -> None:
    p = sub.add_parser("demo", help="the whole pipeline on the shipped patient with the shipped models",
                       description="Grids from the shipped patient (the MNI152 template's T1 and CST with synthetic vessels), plans with every planner on 2D and 3D pairs, the feasibility oracle, reports, pictures, Markups curves, an access map, a clearance profile, a steering file and a Slicer scene, all in one folder.",
                       epilog="example:\n  catheter-rl-planner demo --out demo-output",
                       formatter_class=ExamplesFormatter)
    p.add_argument("--out", default="demo-output", help="output folder (default demo-output)")
    p.add_argument("--pairs", type=int, default=5, help="entry/target pairs per map (default 5)")
    add_device_arguments(p, "override the device's outer diameter, mm (the demo's grids are built for it)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..demo import run_demo, summary_table

    from ..demo import DEMO_PLANNERS

    device = device_from_args(args)
    bar = ProgressLine(2 * args.pairs * len(DEMO_PLANNERS), "demo")
    summary = run_demo(args.out, args.pairs, device=device, progress=lambda record: bar.advance(
        f"{record['planner']} pair {record['pair']}"))
    bar.close()
    print(summary_table(summary))
    print(f"written to {args.out} in {summary['wall_time_s']} s (report_2d.md, report_3d.md, trajectories/, grids)")
    return 0

