"""``catheter-rl-planner evaluate``: the paper's leave-one-out protocol."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ..errors import InputReadError, PlannerInputError
from .common import ExamplesFormatter, ProgressLine, add_conversion_argument, add_device_arguments, add_ga3c_arguments, add_ray_argument, device_from_args, parse_id_list


def add_parser(sub) -> None:
    p = sub.add_parser("evaluate", help="the paper's evaluation protocol on the cohort",
                       description="GA3C vs A* and RRT* on held-out patients: success, time, smoothness, "
                                   "Mann-Whitney U tests, box plots and a Markdown report.",
                       epilog="examples:\n  catheter-rl-planner evaluate --dim 3 --folds all --pairs 20 --out eval3d\n  catheter-rl-planner evaluate --dim 2 --folds 7 --planners arcs,lattice --objective shortest --out eval2d",
                       formatter_class=ExamplesFormatter)
    p.add_argument("--dim", type=int, choices=(2, 3), required=True,
                   help="3: the 3D grids; 2: the coronal 2D maps through the target")
    p.add_argument("--model", help="GA3C model for the held-out patient (default: the shipped model)")
    p.add_argument("--model-dir", help="folder of per-fold models ga3c[_steer]_<dim>d_fold<N>.safetensors "
                                       "(default: the shipped leave-one-out models, Resources/Models/folds)")
    p.add_argument("--pairs", type=int, default=20, help="entry/target pairs per test patient (default 20)")
    p.add_argument("--folds", default="7", help="'all' (leave-one-out over the 7 patients) or patient ids, e.g. 7")
    p.add_argument("--planners", default="ga3c,astar,rrtstar,arcs,lattice",
                   help="planners to compare (default ga3c,astar,rrtstar,arcs,lattice); the lattice oracle always runs")
    add_device_arguments(p, "override the device's outer diameter, mm (the cohort grids' margins are redone)")
    p.add_argument("--objective", choices=("safest", "shortest"), default="safest",
                   help="the curvature planners' objective (default safest); the oracle always finds the shortest")
    p.add_argument("--oracle-budget-s", type=float, default=10.0,
                   help="time budget of the lattice oracle per pair (default 10 s)")
    p.add_argument("--rrtstar-budget-s", type=float, default=1.0, help="RRT*'s time budget per pair, s (default 1)")
    add_conversion_argument(p)
    add_ga3c_arguments(p)
    p.add_argument("--out", required=True, help="output folder: report, records, figures (replaced whole; a folder "
                                                "holding anything but an earlier run is refused)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    add_ray_argument(p, "evaluate each held-out patient as a Ray task: on a local Ray instance, or on the "
                         "cluster at ADDRESS (auto, HOST:PORT or ray://HOST:PORT)")
    p.set_defaults(func=run)


def _evaluation_config(args: argparse.Namespace):
    from ..evaluation.protocol import EvaluationConfig
    from ..anatomy.cohort import DEFAULT_PATIENT_IDS
    from ..model.model_io import fold_model_path

    folds = tuple(range(1, 8)) if args.folds == "all" else tuple(parse_id_list(args.folds))
    repeated = sorted({fold for fold in folds if folds.count(fold) > 1})
    if repeated:
        raise PlannerInputError(f"--folds names fold {repeated[0]} more than once; each fold is evaluated once")
    unknown = [fold for fold in folds if fold not in DEFAULT_PATIENT_IDS]
    if unknown:
        raise PlannerInputError(f"fold {unknown[0]} is no patient of the cohort; the folds are "
                                f"{DEFAULT_PATIENT_IDS[0]}-{DEFAULT_PATIENT_IDS[-1]}")
    model_paths = {}
    device = device_from_args(args)
    if args.model:
        if len(folds) != 1:
            raise PlannerInputError("--model serves one fold; use --model-dir for several folds")
        model_paths[folds[0]] = args.model
    if args.model_dir:
        if not Path(args.model_dir).is_dir():
            raise InputReadError(f"--model-dir '{args.model_dir}' is not a folder")
        for fold in folds:
            candidate = fold_model_path(args.dim, fold, args.model_dir, args.ga3c_action_space,
                                        device is not None and device.ramped)
            if not candidate.exists() and "ga3c" in args.planners:
                raise InputReadError(f"--model-dir '{args.model_dir}' has no model for fold {fold} ({candidate.name}); "
                                     "every fold needs its own model")
            if candidate.exists():
                model_paths[fold] = str(candidate)
    planners = tuple(p.strip() for p in args.planners.split(",") if p.strip())
    from ..planning.registry import planner_names
    unknown_planners = [name for name in planners if name not in planner_names()]
    if unknown_planners or not planners:
        raise PlannerInputError(f"unknown planner '{(unknown_planners or [''])[0]}' in --planners; choose from "
                                f"{', '.join(planner_names())}")
    if not (args.oracle_budget_s is not None and args.oracle_budget_s > 0 and args.oracle_budget_s < 3600):
        raise PlannerInputError(f"--oracle-budget-s must be in (0, 3600) s, got {args.oracle_budget_s}")
    return EvaluationConfig(device=device, oracle_budget_s=args.oracle_budget_s, dim=args.dim, pairs=args.pairs, folds=folds, planners=planners, model_paths=model_paths,
                            rrtstar_budget_s=args.rrtstar_budget_s, fallback=args.ga3c_fallback,
                            conversion=args.conversion, ga3c_action_space=args.ga3c_action_space,
                            ga3c_k=args.ga3c_k, ga3c_reversed_fraction=args.ga3c_reversed,
                            ga3c_reaim_insertions=not args.ga3c_no_reaim, objective=args.objective)


def run(args: argparse.Namespace) -> int:
    from ..evaluation.protocol import json_summary, run_evaluation, write_outputs
    from ..io_utils import check_output_folder, output_folder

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

