"""``catheter-rl-planner cohort``: the default cohort's images."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from .common import ExamplesFormatter, parse_id_list


def add_parser(sub) -> None:
    p = sub.add_parser("cohort", help="generate the default patient cohort's images",
                       description="Write patients' T1, ToF, CST (label and streamlines) and targets.",
                       epilog="example:\n  catheter-rl-planner cohort --patients 1-7 --out cohort",
                       formatter_class=ExamplesFormatter)
    p.add_argument("--patients", default="1-7", help="patient ids, for example '1-7' or '1,3' (default 1-7)")
    p.add_argument("--resolution", choices=("full", "reduced"), default="full",
                   help="full: 1 mm images (the default); reduced: 2 mm, for quick tests")
    p.add_argument("--out", required=True, help="output folder (one subfolder per patient)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..anatomy import cohort

    for patient_id in parse_id_list(args.patients):
        started = time.perf_counter()
        files = cohort.generate_patient(patient_id, Path(args.out) / f"patient_{patient_id:02d}", args.resolution)
        print(f"patient {patient_id}: {files.directory} ({time.perf_counter() - started:.1f} s)")
    return 0

