"""``catheter-rl-planner train``: a GA3C model."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from .common import ExamplesFormatter, add_ray_argument


def add_parser(sub) -> None:
    p = sub.add_parser("train", help="train a GA3C model",
                       description="Train a GA3C model; checkpoints, CSV and TensorBoard logs go to RUN_DIR.",
                       epilog="example:\n  catheter-rl-planner train --out run --max-minutes 60   (then --resume to continue)",
                       formatter_class=ExamplesFormatter)
    p.add_argument("--config", help="training config (JSON, the fields of TrainConfig); default: the defaults")
    p.add_argument("--out", required=True, help="run folder")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    p.add_argument("--max-minutes", type=float, help="stop (with a checkpoint) after this many minutes")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    add_ray_argument(p, "run the agents as Ray actors: on a local Ray instance, or on the cluster at ADDRESS "
                         "(auto, HOST:PORT or ray://HOST:PORT); the predictor and trainer stay in this process")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..training.config import TrainConfig
    from ..training.ga3c import GA3C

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

