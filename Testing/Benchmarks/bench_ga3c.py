"""Benchmark: end-to-end GA3C training throughput on this machine (2D and 3D cohort maps).

    .venv/bin/python Testing/Benchmarks/bench_ga3c.py [--seconds 60] [--json]

Runs the real trainer (agent processes, predictor and trainer threads) for a fixed wall time on the
cohort's training maps (patients 1-6, 2 mm grids; 2D: coronal slices through the target) with the
shipped models' configurations (Resources/Models/configs/ga3c_<dim>d.json), and reports environment steps per second measured after a warm-up, the mean
predictor batch (states per forward pass), the trainer batch (samples per update), updates per
second and the policy lag (optimiser updates between an action's prediction and its training).

Targets: >= 20,000 env steps/s in 2D, >= 5,000 in 3D.
"""

from __future__ import annotations

import argparse
import csv
import json
import tempfile
from pathlib import Path

from CatheterRLPlannerLib.training.config import TrainConfig
from CatheterRLPlannerLib.training.ga3c import GA3C

TARGETS = {2: 20_000, 3: 5_000}
CONFIGS = Path(__file__).resolve().parents[2] / "Resources" / "Models" / "configs"


def run(ndim: int, seconds: float, overrides: dict, ray_address: str | None = None, stem: str = "ga3c") -> dict:
    """One timed training run of the config ``<stem>_<ndim>d.json``, its agents as processes or
    (``ray_address``) as Ray actors."""
    # The configuration the shipped models are trained with, run for a fixed time.
    base = TrainConfig.load(CONFIGS / f"{stem}_{ndim}d.json").to_dict()
    base.update(dict(total_steps=10**10, log_seconds=5.0, eval_episodes=0, checkpoint_minutes=10**6))
    base.update(overrides)
    config = TrainConfig.from_dict(base)
    with tempfile.TemporaryDirectory() as tmp:
        trainer = GA3C(config, Path(tmp) / "run", progress=False, ray_address=ray_address)
        summary = trainer.train(max_seconds=seconds)
        rows = list(csv.DictReader(open(Path(tmp) / "run" / "progress.csv")))
    # Skip the first interval (agent start-up and compilation) and the final summary row.
    steady = [r for r in rows[1:-1]]
    steps = sum(float(r["steps_per_s"]) for r in steady) / max(len(steady), 1)
    updates_per_s = summary["updates"] / max(summary["wall_time_s"], 1e-9)
    return {"dim": f"{ndim}D", "config": f"{stem}_{ndim}d", "agents_as": summary["agents_as"], "agents": config.agents, "envs_per_agent": config.envs_per_agent,
            "t_max": config.t_max, "network_parameters": trainer.network.parameter_count(),
            "env_steps_per_s": round(steps), "env_steps_total": summary["env_steps"],
            "wall_time_s": round(summary["wall_time_s"], 1), "predictor_batch_states": round(summary["predictor_batch"], 1),
            "trainer_batch_samples": summary["trainer_batch"], "updates_per_s": round(updates_per_s, 2),
            "policy_lag_updates": round(summary["policy_lag"], 3), "target_steps_per_s": TARGETS[ndim],
            "meets_target": steps >= TARGETS[ndim]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--dims", default="2,3")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=JSON",
                        help="override a TrainConfig field, e.g. --set envs_per_agent=512")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    overrides = {key: json.loads(value) for key, value in (item.split("=", 1) for item in args.set)}
    results = [run(int(d), args.seconds, overrides) for d in args.dims.split(",")]
    if args.json:
        print(json.dumps(results, indent=2))
        return
    for r in results:
        print(f"{r['dim']}: {r['env_steps_per_s']:,} env steps/s (target {r['target_steps_per_s']:,}: "
              f"{'met' if r['meets_target'] else 'MISSED'}), predictor batch {r['predictor_batch_states']} states, "
              f"trainer batch {r['trainer_batch_samples']} samples, {r['updates_per_s']} updates/s, "
              f"policy lag {r['policy_lag_updates']} updates")


if __name__ == "__main__":
    main()
