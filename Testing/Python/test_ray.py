"""Ray, for real, on a local instance of two CPUs (no network beyond loopback): evaluation folds as
tasks, training folds as tasks, and GA3C's agents as actors that learn, survive a kill and resume.

The module shares one Ray instance; it takes about three minutes on 2 cores.
"""

from __future__ import annotations

import importlib.util
import json
import os
import signal
from pathlib import Path

import pytest

ray = pytest.importorskip("ray", reason="the test extra installs Ray; without it these tests cannot run")

from CatheterRLPlannerLib import cluster
from CatheterRLPlannerLib.cli import main
from CatheterRLPlannerLib.errors import PlannerInputError
from CatheterRLPlannerLib.evaluation.protocol import EvaluationConfig, run_evaluation
from CatheterRLPlannerLib.model.model_io import MODEL_NAME, load_model
from CatheterRLPlannerLib.training.ga3c import GA3C, evaluate_policy
from CatheterRLPlannerLib.training.maps import holdout_maps

from conftest import SMALL_MODEL_HOLDOUT_SUCCESS, run_through_an_agent_kill, small_training_config

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def local_ray():
    if ray.is_initialized():
        ray.shutdown()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield cluster.connect("local")
    ray.shutdown()


def _without_times(rows: list[dict]) -> list[dict]:
    return [{key: value for key, value in row.items() if key != "time_s"} for row in rows]


def test_bad_ray_addresses_are_one_line_and_exit_2(tmp_path, capsys):
    if ray.is_initialized():
        pytest.skip("a connected process keeps its cluster; this runs before the module's instance starts")
    with pytest.raises(PlannerInputError, match="no Ray cluster answers"):
        cluster.connect("127.0.0.1:1")
    code = main(["evaluate", "--dim", "2", "--folds", "7", "--pairs", "1", "--planners", "astar",
                 "--out", str(tmp_path / "out"), "--ray", "not-an-address"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "Ray address" in err
    code = main(["train", "--out", str(tmp_path / "run"), "--ray", "127.0.0.1:1"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "no Ray cluster answers" in err
    assert not (tmp_path / "out").exists() and not (tmp_path / "run").exists()


def test_an_evaluation_on_ray_gives_the_serial_records(local_ray, tmp_path, capsys):
    config = EvaluationConfig(dim=2, pairs=3, folds=(6, 7), planners=("astar", "arcs", "ga3c"))
    serial = run_evaluation(config)
    seen = []
    distributed = run_evaluation(config, progress=seen.append, ray_address="local")
    assert len(serial["records"]) == 2 * 3 * 3
    # The same records in the same order; only the measured times differ.
    assert _without_times(distributed["records"]) == _without_times(serial["records"])
    assert _without_times(distributed["oracle"]) == _without_times(serial["oracle"])
    assert sorted(r["fold"] for r in seen) == sorted(r["fold"] for r in serial["records"])
    assert distributed["summary"]["planners"].keys() == serial["summary"]["planners"].keys()
    code = main(["evaluate", "--dim", "2", "--folds", "6,7", "--pairs", "2", "--planners", "astar,arcs",
                 "--out", str(tmp_path / "eval"), "--ray", "--json"])
    printed = json.loads(capsys.readouterr().out)
    assert code == 0 and (tmp_path / "eval" / "report_2d.md").exists()
    assert printed["oracle"]["pairs"] == 4 and set(printed) == {"astar", "arcs", "oracle"}


def _train_folds():
    spec = importlib.util.spec_from_file_location("train_folds", ROOT / "Resources" / "Models" / "configs" /
                                                  "train_folds.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_training_folds_as_ray_tasks_matches_the_serial_run(local_ray, tmp_path):
    config_file = tmp_path / "tiny.json"
    config_file.write_text(json.dumps(small_training_config(total_steps=4000, log_seconds=1).to_dict()), encoding="utf-8")
    train_folds = _train_folds()
    common = ["--dim", "2", "--folds", "6,7", "--config", str(config_file)]
    assert train_folds.main(common + ["--runs", str(tmp_path / "serial_runs"),
                                      "--models-out", str(tmp_path / "serial")]) == 0
    assert train_folds.main(common + ["--runs", str(tmp_path / "ray_runs"), "--models-out", str(tmp_path / "ray"),
                                      "--ray", "--cpus-per-fold", "1"]) == 0
    serial_files = sorted(p.name for p in (tmp_path / "serial").iterdir())
    assert serial_files == sorted(p.name for p in (tmp_path / "ray").iterdir()) and len(serial_files) == 6
    for fold in (6, 7):
        cards = [json.loads((tmp_path / where / f"ga3c_steer_2d_fold{fold}_card.json").read_text(encoding="utf-8"))
                 for where in ("serial", "ray")]
        # The same fold config (held-out patient, seed, budget) trained to its budget both ways; the
        # asynchronous trainer's weights differ from run to run, so they are not compared.
        assert cards[0]["config"] == cards[1]["config"] and cards[0]["config"]["holdout_patient"] == fold
        assert all(card["env_steps"] >= 4000 for card in cards)
        load_model(tmp_path / "ray" / f"ga3c_steer_2d_fold{fold}.safetensors")
    # Resumable per fold, as the serial run: a finished fold is not trained again.
    assert train_folds.main(common + ["--runs", str(tmp_path / "ray_runs"), "--models-out", str(tmp_path / "ray"),
                                      "--ray"]) == 0


def test_ray_actor_agents_learn_to_reach_unseen_targets(local_ray, tmp_path):
    attempts = []
    for seed in (3, 4):          # as the process agents' learning test: one retry with the next seed
        config = small_training_config(seed=seed)
        run = tmp_path / f"seed{seed}"
        summary = GA3C(config, run, progress=False, ray_address="local").train()
        network, _ = load_model(run / MODEL_NAME)
        unseen = evaluate_policy(network, holdout_maps(config), config.env, 300, seed=21, greedy=False)
        attempts.append(unseen["success_rate"])
        if unseen["success_rate"] >= SMALL_MODEL_HOLDOUT_SUCCESS:
            break
    print(f"Ray actor agents: unseen-map success {attempts} after {summary['env_steps']} steps in "
          f"{summary['wall_time_s']:.0f} s")
    assert summary["agents_as"] == "ray actors" and summary["env_steps"] >= config.total_steps
    assert max(attempts) >= SMALL_MODEL_HOLDOUT_SUCCESS


def test_a_killed_actor_is_replaced_and_a_ray_run_resumes(local_ray, tmp_path):
    run = tmp_path / "run"
    trainer = GA3C(small_training_config(total_steps=10**9), run, progress=False, ray_address="local")
    victims = []

    def kill_first_actor():
        victims.append((trainer.processes[0], trainer.processes[0].actor_pid()))
        os.kill(victims[0][1], signal.SIGKILL)

    result = run_through_an_agent_kill(trainer, kill_first_actor, start_timeout_s=40)
    victim, victim_pid = victims[0]
    assert "Actor" in (victim.error or ""), victim.error
    assert trainer.processes[0].actor is not victim.actor and not trainer.processes[0].is_alive()
    saved = result["env_steps"]
    # --resume continues the run with actors: the checkpointed environments go to the new actors.
    resumed = GA3C(small_training_config(total_steps=saved + 20_000), run, resume=True, progress=False,
                   ray_address="local")
    assert resumed.counters["env_steps"] == saved and all(resumed.restore_env)
    summary = resumed.train()
    assert summary["env_steps"] >= saved + 20_000 and summary["resumes"] == 1
    rows = (run / "progress.csv").read_text(encoding="utf-8").splitlines()
    steps = [float(row.split(",")[1]) for row in rows[1:]]
    assert steps == sorted(steps)


def test_train_cli_with_ray(local_ray, tmp_path, capsys):
    config = tmp_path / "config.json"
    config.write_text(json.dumps(small_training_config(total_steps=3000, log_seconds=1).to_dict()), encoding="utf-8")
    code = main(["train", "--config", str(config), "--out", str(tmp_path / "run"), "--quiet", "--ray"])
    summary = json.loads(capsys.readouterr().out)
    assert code == 0 and summary["agents_as"] == "ray actors" and summary["env_steps"] >= 3000
    assert (tmp_path / "run" / "progress.csv").exists() and (tmp_path / "run" / MODEL_NAME).exists()
    assert any((tmp_path / "run" / "tensorboard").iterdir())
