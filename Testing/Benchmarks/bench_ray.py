"""Benchmark: GA3C training throughput with the agents as Ray actors against agent processes.

    .venv/bin/python Testing/Benchmarks/bench_ray.py [--seconds 45] [--repeats 2] [--dims 2,3] [--json]

Runs the real trainer on the cohort's training maps with the shipped steering configs
(``Resources/Models/configs/ga3c_steer_<dim>d.json``) for a fixed wall time, alternately with
agent processes (the default) and with the same agents as actors of a local Ray instance on this
machine's cores, and reports each run's steady env steps/s (after the first logging interval), the
median per configuration and the Ray/processes ratio of the same run. Each Ray step is one round
trip to the actor (the actions out; observations, rewards and environment state back), so the
ratio is the price of running the rollout workers anywhere.
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

from bench_ga3c import run

from CatheterRLPlannerLib import cluster

RESULTS = Path(__file__).resolve().parent / "results"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=45.0)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--dims", default="2,3")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--save", help="also write the results to this JSON file")
    args = parser.parse_args()
    info = cluster.connect("local")
    results = []
    for ndim in (int(d) for d in args.dims.split(",")):
        runs = {"processes": [], "ray actors": []}
        for _ in range(args.repeats):          # alternate, so that drift in the machine hits both alike
            for name, address in (("processes", None), ("ray actors", "local")):
                runs[name].append(run(ndim, args.seconds, {"log_seconds": 5.0}, ray_address=address, stem="ga3c_steer"))
        medians = {name: statistics.median(r["env_steps_per_s"] for r in rows) for name, rows in runs.items()}
        results.append({"dim": f"{ndim}D", "config": f"ga3c_steer_{ndim}d", "seconds_per_run": args.seconds,
                        "repeats": args.repeats, "ray_cpus": info["cpus"],
                        "env_steps_per_s": {name: [r["env_steps_per_s"] for r in rows] for name, rows in runs.items()},
                        "median_env_steps_per_s": medians,
                        "ray_to_processes": round(medians["ray actors"] / max(medians["processes"], 1e-9), 3),
                        "policy_lag": {name: [r["policy_lag_updates"] for r in rows] for name, rows in runs.items()}})
    if args.save:
        Path(args.save).write_text(json.dumps(results, indent=2), encoding="utf-8")
    if args.json:
        print(json.dumps(results, indent=2))
        return
    for r in results:
        m = r["median_env_steps_per_s"]
        print(f"{r['dim']}: processes {m['processes']:,.0f} env steps/s, Ray actors {m['ray actors']:,.0f} "
              f"({r['ray_to_processes']:.2f}x), runs {r['env_steps_per_s']}")


if __name__ == "__main__":
    main()
