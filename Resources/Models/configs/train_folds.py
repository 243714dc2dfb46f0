"""Train the leave-one-out GA3C models: for each patient, a model that never saw that patient.

    python Resources/Models/configs/train_folds.py --dim 2 [--action-space steer|grid] [--folds 1,2,...]
        [--total-steps N]

Each fold's config is the shipped ``<stem>.json`` (``ga3c_steer_<dim>d`` for the steering action
space, ``ga3c_<dim>d`` for the paper's cell moves) with that patient held out and the other six
trained on. Runs go to ``runs/folds/<stem>_fold<N>/`` (resumable: a stopped run continues from its
checkpoint, and a model trained for fewer steps than asked is continued), and the finished model
and its card are copied to ``Resources/Models/folds/<stem>_fold<N>.safetensors``, where
``evaluate --folds all`` finds them. The fold of the shipped default model is patient 7, which is
also copied to ``Resources/Models/<stem>.safetensors`` with ``--ship-default``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

from CatheterRLPlannerLib.model.model_io import model_stem

MODELS = Path(__file__).resolve().parents[1]
PATIENTS = tuple(range(1, 8))


def fold_config(dim: int, fold: int, total_steps: int | None, seed: int | None = None,
                action_space: str = "steer", config_name: str | None = None) -> dict:
    name = config_name or model_stem(dim, action_space)
    config = json.loads((MODELS / "configs" / f"{name}.json").read_text())
    config["holdout_patient"] = fold
    config["train_patients"] = [p for p in PATIENTS if p != fold]
    config["seed"] = int(config.get("seed", 0)) * 100 + fold if seed is None else int(seed)
    if total_steps:
        config["total_steps"] = int(total_steps)
    return config


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dim", type=int, choices=(2, 3), required=True)
    parser.add_argument("--action-space", choices=("steer", "grid"), default="steer")
    parser.add_argument("--folds", default="1,2,3,4,5,6,7")
    parser.add_argument("--total-steps", type=int, help="override the shipped config's step budget")
    parser.add_argument("--runs", default="runs/folds")
    parser.add_argument("--seed", type=int, help="override the fold's seed (<config seed> * 100 + fold), to retry "
                                                 "a run that did not generalise; delete its model and run folder first")
    parser.add_argument("--ship-default", action="store_true", help="also copy fold 7 over the default model")
    parser.add_argument("--config", help="another config of Resources/Models/configs (its stem, e.g. "
                                         "ga3c_steer_devices_2d) to train the folds from")
    parser.add_argument("--models-out", help="where the fold models go (default Resources/Models/folds); "
                                             "evaluate --model-dir reads them there")
    args = parser.parse_args(argv)
    out = Path(args.models_out) if args.models_out else MODELS / "folds"
    out.mkdir(parents=True, exist_ok=True)
    for fold in (int(f) for f in args.folds.split(",")):
        stem = model_stem(args.dim, args.action_space)
        name = f"{stem}_fold{fold}"
        target = out / f"{name}.safetensors"
        config = fold_config(args.dim, fold, args.total_steps, args.seed, args.action_space, args.config)
        run = Path(args.runs) / name
        if target.exists():
            trained_steps = json.loads((out / f"{name}_card.json").read_text())["env_steps"]
            if trained_steps >= config["total_steps"]:
                print(f"{name}: already trained ({target}, {trained_steps:,} steps)", flush=True)
                continue
            if not (run / "checkpoint.pt").exists():
                print(f"{name}: trained for {trained_steps:,} steps, but {run} has no checkpoint to continue; "
                      "delete the model to train afresh", file=sys.stderr)
                return 2
            print(f"{name}: continuing from {trained_steps:,} to {config['total_steps']:,} steps", flush=True)
        run.mkdir(parents=True, exist_ok=True)
        config_path = run / "fold_config.json"
        config_path.write_text(json.dumps(config, indent=2))
        command = [sys.executable, "-m", "CatheterRLPlannerLib.cli", "train", "--config", str(config_path),
                   "--out", str(run), "--quiet"]
        if (run / "checkpoint.pt").exists():
            command.append("--resume")
        print(f"{name}: training ({' '.join(command)})", flush=True)
        subprocess.run(command, check=True)
        for suffix in (".safetensors", "_card.json"):
            source = run / f"model{suffix}"
            shutil.copyfile(source, out / f".{name}{suffix}.partial")
            (out / f".{name}{suffix}.partial").replace(out / f"{name}{suffix}")
        shutil.copyfile(run / "progress.csv", out / f"{name}_progress.csv")
        if fold == 7 and args.ship_default:
            for suffix in (".safetensors", "_card.json"):
                shutil.copyfile(out / f"{name}{suffix}", MODELS / f"{stem}{suffix}")
            shutil.copyfile(out / f"{name}_progress.csv", MODELS / f"{stem}_progress.csv")
        print(f"{name}: done -> {target}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
