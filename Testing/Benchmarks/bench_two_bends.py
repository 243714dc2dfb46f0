"""Does the learned steering matter? GA3C with several 2D models on mazes that need two bends.

    python Testing/Benchmarks/bench_two_bends.py [--mazes 32] [--k 8,64] [--kappa-max 0.03]
        [--model NAME=PATH ...] [--out FILE]

Each maze (``anatomy.synthetic.two_wall_maze``, seed 2020) is crossed by two walls whose gaps lie
on opposite sides, so no single arc passes. Every model plans every maze with the same rollout
count, insertions and connections; only the policy differs. Besides the shipped default 2D
steering model and any ``--model``, two controls run: ``untrained``, a network of the shipped
architecture with freshly drawn weights (seed 0), and ``arcs``, the closed-form family. Prints,
per model and rollout count, how many mazes got a feasible plan (every returned plan is checked
by the shared metrics).
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import save_file

from CatheterRLPlannerLib.anatomy.synthetic import two_wall_maze
from CatheterRLPlannerLib.device import Device
from CatheterRLPlannerLib.io_utils import write_json_atomic
from CatheterRLPlannerLib.training.config import TrainConfig
from CatheterRLPlannerLib.model.model_io import card_path_for, default_model_path, load_model
from CatheterRLPlannerLib.model.network import ActorCritic
from CatheterRLPlannerLib.planning import PlanningProblem, make_planner
from CatheterRLPlannerLib.planning.measure import plan_and_measure

RADIUS_MM = 1.0


def untrained_copy(model_path: Path, path: Path, seed: int = 0) -> Path:
    """A model with ``model_path``'s architecture and card but freshly drawn weights, written to ``path``."""
    trained, card = load_model(model_path)
    torch.manual_seed(seed)
    network = ActorCritic(trained.env_config, TrainConfig.from_dict(card["config"]).network)
    save_file({name: tensor.contiguous() for name, tensor in network.state_dict().items()}, str(path))
    card_path_for(path).write_text(json.dumps({**card, "weights": f"untrained (seed {seed})"}), encoding="utf-8")
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--mazes", type=int, default=32)
    parser.add_argument("--k", default="8,64", help="rollout counts, comma-separated")
    parser.add_argument("--kappa-max", type=float, default=0.03)
    parser.add_argument("--model", action="append", default=[], metavar="NAME=PATH", help="another 2D steering model")
    parser.add_argument("--out", help="write the counts as JSON")
    args = parser.parse_args()
    counts = [int(k) for k in args.k.split(",")]
    rng = np.random.default_rng(2020)
    device = Device("maze", kappa_max_per_mm=args.kappa_max, diameter_mm=2 * RADIUS_MM)
    problems = []
    for index in range(args.mazes):
        grid, entry, target = two_wall_maze(rng, RADIUS_MM)
        problems.append(PlanningProblem(grid, entry, target, device=device, seed=index))
    with tempfile.TemporaryDirectory() as folder:
        shipped = default_model_path(2, "steer")
        models = {"shipped": shipped, "untrained": untrained_copy(shipped, Path(folder) / "untrained.safetensors")}
        for item in args.model:
            name, _, path = item.partition("=")
            models[name] = Path(path)
        results = {}
        for name, path in models.items():
            results[name] = {}
            for k in counts:
                planner = make_planner("ga3c", model_path=str(path), k=k)
                feasible = 0
                for problem in problems:
                    measured = plan_and_measure(planner, problem)
                    if measured.result.success:
                        assert measured.metrics.feasible, (name, k, problem.seed)
                        feasible += 1
                results[name][k] = feasible
            print(f"{name:<16} " + "  ".join(f"K={k}: {results[name][k]:>3} of {args.mazes}" for k in counts),
                  flush=True)
        arcs = sum(plan_and_measure(make_planner("arcs"), problem).result.success for problem in problems)
        results["arcs"] = arcs
        print(f"{'arcs':<16} {arcs} of {args.mazes}")
    if args.out:
        write_json_atomic(args.out, {"mazes": args.mazes, "kappa_max_per_mm": args.kappa_max, "feasible": results})


if __name__ == "__main__":
    main()
