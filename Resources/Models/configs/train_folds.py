"""Train the leave-one-out GA3C models: for each patient, a model that never saw that patient.

    python Resources/Models/configs/train_folds.py --dim 2 [--action-space steer|grid] [--folds 1,2,...]
        [--total-steps N] [--ray [ADDRESS]]

Each fold's config is the shipped ``<stem>.json`` (``ga3c_steer_<dim>d`` for the steering action
space, ``ga3c_<dim>d`` for the paper's cell moves) with that patient held out and the other six
trained on. Runs go to ``runs/folds/<stem>_fold<N>/`` (resumable: a stopped run continues from its
checkpoint, and a model trained for fewer steps than asked is continued), and the finished model
and its card are copied to ``Resources/Models/folds/<stem>_fold<N>.safetensors``, where
``evaluate --folds all`` finds them. The fold of the shipped default model is patient 7, which is
also copied to ``Resources/Models/<stem>.safetensors`` with ``--ship-default``.

With ``--ray`` every fold is a Ray task (:mod:`CatheterRLPlannerLib.cluster`), on a local instance
or a cluster; each task trains as the serial run does and hands the model's files back to this
machine, which installs them as they finish.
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
    path = Path(name) if name.endswith(".json") else MODELS / "configs" / f"{name}.json"
    config = json.loads(path.read_text())
    config["holdout_patient"] = fold
    config["train_patients"] = [p for p in PATIENTS if p != fold]
    config["seed"] = int(config.get("seed", 0)) * 100 + fold if seed is None else int(seed)
    if total_steps:
        config["total_steps"] = int(total_steps)
    return config


FOLD_FILES = ("model.safetensors", "model_card.json", "progress.csv")


def train_fold(name: str, run: str, config: dict, resume: bool) -> dict:
    """Train one fold into the run folder ``run`` (a subprocess, as a user's ``train``); returns the
    finished model's files by name (bytes), so that a Ray task on another node hands them back."""
    run_path = Path(run)
    run_path.mkdir(parents=True, exist_ok=True)
    config_path = run_path / "fold_config.json"
    config_path.write_text(json.dumps(config, indent=2))
    command = [sys.executable, "-m", "CatheterRLPlannerLib.cli", "train", "--config", str(config_path),
               "--out", str(run_path), "--quiet"]
    if resume:
        command.append("--resume")
    print(f"{name}: training ({' '.join(command)})", flush=True)
    finished = subprocess.run(command)
    if finished.returncode != 0:
        return {"error": f"{name}: training failed (exit code {finished.returncode}); its run folder is {run_path}"}
    return {file: (run_path / file).read_bytes() for file in FOLD_FILES}


def install_fold(out: Path, name: str, files: dict, ship_default: bool, stem: str, fold: int) -> None:
    """Write a trained fold's model, card and progress log to ``out`` (each swapped in whole)."""
    targets = {"model.safetensors": f"{name}.safetensors", "model_card.json": f"{name}_card.json",
               "progress.csv": f"{name}_progress.csv"}
    for file, target in targets.items():
        partial = out / f".{target}.partial"
        partial.write_bytes(files[file])
        partial.replace(out / target)
    if fold == 7 and ship_default:
        for file, target in targets.items():
            shutil.copyfile(out / target, MODELS / target.replace(f"{name}", stem))
    print(f"{name}: done -> {out / targets['model.safetensors']}", flush=True)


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
                                         "ga3c_steer_fixed_limit_2d), or a config file (.json), to train the folds from")
    parser.add_argument("--models-out", help="where the fold models go (default Resources/Models/folds); "
                                             "evaluate --model-dir reads them there")
    parser.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                        help="train each fold as a Ray task: on a local Ray instance, or on the cluster at ADDRESS "
                             "(auto, HOST:PORT, ray://HOST:PORT); the models come back to this machine")
    parser.add_argument("--cpus-per-fold", type=float,
                        help="with --ray, the CPUs each fold's task reserves (default: its agents plus one for "
                             "the learner, at most the cluster's CPUs)")
    args = parser.parse_args(argv)
    out = Path(args.models_out) if args.models_out else MODELS / "folds"
    out.mkdir(parents=True, exist_ok=True)
    # A config whose curvature ramps names its folds ga3c_steer_ramped_<dim>d_fold<N>, where the planner looks.
    ramped = bool(fold_config(args.dim, 7, None, None, args.action_space, args.config)["env"].get(
        "curvature_rate_range_per_mm2"))
    stem = model_stem(args.dim, args.action_space, ramped)
    jobs = []
    for fold in (int(f) for f in args.folds.split(",")):
        name = f"{stem}_fold{fold}"
        target = out / f"{name}.safetensors"
        config = fold_config(args.dim, fold, args.total_steps, args.seed, args.action_space, args.config)
        # Absolute, so that a Ray worker (whose working folder is not this one) finds the same run.
        run = (Path(args.runs) / name).resolve()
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
        jobs.append((fold, name, str(run), config, (run / "checkpoint.pt").exists()))
    failed = 0

    def finish(fold, name, files) -> None:
        nonlocal failed
        if "error" in files:
            print(files["error"], file=sys.stderr, flush=True)
            failed += 1
        else:
            install_fold(out, name, files, args.ship_default, stem, fold)

    if args.ray is None:
        for fold, name, run, config, resume in jobs:
            finish(fold, name, train_fold(name, run, config, resume))
    elif jobs:
        from CatheterRLPlannerLib import cluster
        from CatheterRLPlannerLib.errors import PlannerInputError

        try:
            info = cluster.connect(args.ray)
        except PlannerInputError as error:
            print(f"train_folds: error: {error}", file=sys.stderr)
            return 2
        cpus = args.cpus_per_fold or min(float(jobs[0][3].get("agents", 2)) + 1.0, info["cpus"])
        task = cluster.remote(train_fold, num_cpus=cpus, max_retries=0)
        print(f"{len(jobs)} folds as Ray tasks of {cpus:g} CPUs on {info['nodes']} node(s), {info['cpus']:g} CPUs",
              flush=True)
        refs = [task.remote(name, run, config, resume) for _, name, run, config, resume in jobs]
        cluster.gather_in_order(refs, lambda index, files: finish(jobs[index][0], jobs[index][1], files))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
