"""The untrained control of the leave-one-out evaluation: per-fold networks with fresh weights.

    python Testing/Benchmarks/untrained_folds.py --dim 3 --out /tmp/untrained3d
    catheter-rl-planner evaluate --dim 3 --folds all --pairs 20 --model-dir /tmp/untrained3d

For every fold model shipped in Resources/Models/folds (the steering ones by default) it writes a
network of the same architecture and card, with weights drawn afresh (seed = the fold number), under
the same file name, so ``evaluate --model-dir`` plans with it exactly as with the shipped models: the
same rollouts, insertions, connections and re-aimed insertions, only the policy differs.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from bench_two_bends import untrained_copy

from CatheterRLPlannerLib.anatomy.cohort import DEFAULT_PATIENT_IDS as COHORT_PATIENT_IDS
from CatheterRLPlannerLib.model.model_io import fold_model_path


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dim", type=int, choices=(2, 3), required=True)
    parser.add_argument("--action-space", choices=("steer", "grid"), default="steer")
    parser.add_argument("--ramped", action="store_true", help="the models that steer a curvature ramping at a "
                                                                 "bounded rate (ga3c_steer_ramped_<dim>d_fold<N>)")
    parser.add_argument("--folds", default=",".join(str(p) for p in COHORT_PATIENT_IDS),
                        help="the folds to copy (default all)")
    parser.add_argument("--out", required=True, help="folder to write the untrained fold models into")
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for fold in (int(f) for f in args.folds.split(",")):
        shipped = fold_model_path(args.dim, fold, action_space=args.action_space, ramped=args.ramped)
        copy = fold_model_path(args.dim, fold, out, args.action_space, args.ramped)
        print(f"fold {fold}: {untrained_copy(shipped, copy, fold)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
