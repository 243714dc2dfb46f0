"""Benchmark: batched environment throughput (steps/s including observation generation).

    .venv/bin/python Testing/Benchmarks/bench_env.py [--envs 1024] [--steps 200] [--resolution full] [--json]

Maps: the cohort's training patients 1-6 (1 mm grids, 256^3; the 2D maps are their coronal slices
through the target). Each step picks a random admissible move for every environment from the
action mask (the time to pick it is reported apart), then steps all environments; resets are
automatic. Reported: environment steps per second counting only ``env.step`` (reward, termination,
auto-reset and the next observation), and the same including the action sampling.

Targets (1024 environments): 2D egocentric >= 1,000,000 steps/s; 3D egocentric >= 100,000 steps/s.
The paper-frame observation is reported too.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from CatheterRLPlannerLib.anatomy import cohort
from CatheterRLPlannerLib.rl import BatchedCatheterEnv, EnvConfig

TARGETS = {("2D", "egocentric"): 1_000_000, ("3D", "egocentric"): 100_000}


def measure(grids, ndim: int, observation: str, n_envs: int, steps: int, seed: int = 0) -> dict:
    env = BatchedCatheterEnv(grids, n_envs, EnvConfig(ndim=ndim, observation=observation), seed=seed)
    rng = np.random.default_rng(seed)
    for _ in range(10):                                  # warm up (compilation is cached on disk)
        env.step((rng.random(env.action_mask.shape) * env.action_mask).argmax(axis=1))
    step_time = 0.0
    sample_time = 0.0
    episodes = 0
    successes = 0
    for _ in range(steps):
        started = time.perf_counter()
        actions = (rng.random(env.action_mask.shape) * env.action_mask).argmax(axis=1)
        sampled = time.perf_counter()
        _, _, terminated, truncated, info = env.step(actions)
        stepped = time.perf_counter()
        sample_time += sampled - started
        step_time += stepped - sampled
        episodes += int((terminated | truncated).sum())
        successes += int(terminated.sum())
    total = n_envs * steps
    return {"dim": f"{ndim}D", "observation": observation, "envs": n_envs, "steps_per_env": steps,
            "observation_shape": list(env.patch_shape), "vector_size": int(env.vector.shape[1]),
            "steps_per_s": total / step_time, "steps_per_s_with_action_sampling": total / (step_time + sample_time),
            "episodes_finished": episodes, "random_policy_success_rate": successes / max(episodes, 1)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", type=int, default=1024)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--resolution", choices=("full", "reduced"), default="full")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    spacing = 1.0 if args.resolution == "full" else 2.0
    grids3d = [cohort.get_grid(pid, args.resolution, spacing_mm=spacing) for pid in range(1, 7)]
    grids2d = [cohort.map2d_through_target(grid) for grid in grids3d]
    results = []
    for ndim, grids in ((2, grids2d), (3, grids3d)):
        for observation in ("egocentric", "frame"):
            steps = args.steps if observation == "egocentric" else max(20, args.steps // 10)
            results.append(measure(grids, ndim, observation, args.envs, steps))
    for result in results:
        target = TARGETS.get((result["dim"], result["observation"]))
        result["target_steps_per_s"] = target
        result["meets_target"] = None if target is None else result["steps_per_s"] >= target
    if args.json:
        print(json.dumps(results, indent=2))
        return
    print(f"{'map':<4} {'observation':<11} {'obs shape':<16} {'steps/s':>12} {'+sampling':>12} {'target':>10}  met")
    for r in results:
        target = f"{r['target_steps_per_s']:,}" if r["target_steps_per_s"] else "-"
        met = {True: "yes", False: "NO", None: "-"}[r["meets_target"]]
        print(f"{r['dim']:<4} {r['observation']:<11} {str(tuple(r['observation_shape'])):<16} "
              f"{r['steps_per_s']:12,.0f} {r['steps_per_s_with_action_sampling']:12,.0f} {target:>10}  {met}")


if __name__ == "__main__":
    main()
