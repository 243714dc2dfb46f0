"""GA3C: it learns, it resumes exactly, it survives a dead worker, and it saves safe files.

The whole file runs in a few minutes on 2 CPU cores.
"""

import json
import os
import signal

import pytest
import torch

from CatheterRLPlannerLib.cli import main
from CatheterRLPlannerLib.errors import InputReadError, PlannerInputError
from CatheterRLPlannerLib.training.config import TrainConfig
from CatheterRLPlannerLib.rl import EnvConfig
from CatheterRLPlannerLib.model.model_io import CARD_NAME, MODEL_NAME, load_model
from CatheterRLPlannerLib.training.ga3c import CHECKPOINT_NAME, GA3C, evaluate_policy
from CatheterRLPlannerLib.training.trainer import n_step_returns
from CatheterRLPlannerLib.training.maps import holdout_maps

from conftest import SMALL_MODEL_HOLDOUT_SUCCESS, run_through_an_agent_kill, small_training_config


def small_config(**overrides) -> TrainConfig:
    return small_training_config(**overrides)


def test_n_step_returns_keep_terminal_reward_and_cut_bootstrap():
    reward = torch.tensor([[-1.0, -1.0], [6.0, -1.0], [-2.0, -1.0]])
    done = torch.tensor([[False, False], [True, False], [False, False]])
    bootstrap = torch.tensor([10.0, 10.0])
    returns = n_step_returns(reward, done, bootstrap, gamma=0.5)
    # Env 0: the episode ends at t=1 with +6 (kept, not clipped); t=2 starts a new one.
    assert returns[1, 0] == pytest.approx(6.0)
    assert returns[0, 0] == pytest.approx(-1.0 + 0.5 * 6.0)
    assert returns[2, 0] == pytest.approx(-2.0 + 0.5 * 10.0)
    assert returns[0, 1] == pytest.approx(-1 + 0.5 * (-1 + 0.5 * (-1 + 0.5 * 10.0)))


def test_ga3c_learns_to_reach_unseen_targets(trained_small_model):
    config, summary = trained_small_model["config"], trained_small_model["summary"]
    random_level = trained_small_model["random_level"]
    assert summary["env_steps"] >= config.total_steps
    # The model the trainer exports (the best training window), on maps it never saw.
    network, card = load_model(trained_small_model["run"] / MODEL_NAME)
    unseen = holdout_maps(config)
    trained = evaluate_policy(network, unseen, config.env, 300, seed=21, greedy=False)
    greedy = evaluate_policy(network, unseen, config.env, 300, seed=21, greedy=True)
    print(f"random policy {random_level['success_rate']:.1%}, trained {trained['success_rate']:.1%} "
          f"(greedy {greedy['success_rate']:.1%}) after {summary['env_steps']} steps in {summary['wall_time_s']:.0f} s;"
          f" weights: {card['weights']}; training runs: {trained_small_model['attempts']}")
    assert random_level["success_rate"] < 0.3
    assert trained["success_rate"] >= SMALL_MODEL_HOLDOUT_SUCCESS
    assert summary["policy_lag"] >= 0 and summary["predictor_batch"] >= config.envs_per_agent


def test_checkpoint_resume_continues_from_the_saved_step(tmp_path):
    run = tmp_path / "run"
    first = GA3C(small_config(total_steps=20_000), run, progress=False)
    first_summary = first.train()
    payload = torch.load(run / CHECKPOINT_NAME, weights_only=True)   # safe to load: no pickled objects
    saved_step = payload["counters"]["env_steps"]
    assert saved_step == first_summary["env_steps"] >= 20_000
    with pytest.raises(PlannerInputError, match="--resume"):
        GA3C(small_config(total_steps=40_000), run, progress=False)
    resumed = GA3C(small_config(total_steps=40_000), run, resume=True, progress=False)
    assert resumed.counters["env_steps"] == saved_step and resumed.counters["resumes"] == 1
    for name, tensor in resumed.network.state_dict().items():
        torch.testing.assert_close(tensor, payload["model"][name])
    optimizer_state = resumed.optimizer.state_dict()["state"]
    for key, state in payload["optimizer"]["state"].items():
        torch.testing.assert_close(optimizer_state[key]["exp_avg"], state["exp_avg"])
    assert resumed.temperature() == pytest.approx(first.temperature())
    assert all(b is not None for b in resumed.boundary) and all(resumed.restore_env)
    summary = resumed.train()
    assert summary["env_steps"] >= 40_000 and summary["resumes"] == 1
    card = json.loads((run / CARD_NAME).read_text(encoding="utf-8"))
    assert card["env_steps"] == summary["env_steps"] and card["code_version"]
    network, loaded_card = load_model(run / MODEL_NAME)
    assert loaded_card["config"]["t_max"] == small_config().t_max
    with pytest.raises(PlannerInputError, match="different"):
        GA3C(small_config(total_steps=60_000, envs_per_agent=64), run, resume=True, progress=False)


def test_killed_worker_is_restarted_and_training_goes_on(tmp_path):
    trainer = GA3C(small_config(total_steps=10**9), tmp_path / "run", progress=False)
    victims = []

    def kill_first_agent():
        victims.append(trainer.processes[0])
        os.kill(victims[0].pid, signal.SIGKILL)

    run_through_an_agent_kill(trainer, kill_first_agent)
    assert trainer.processes[0].pid != victims[0].pid
    assert all(not p.is_alive() for p in trainer.processes)


def test_train_cli_and_config_files(tmp_path, capsys):
    config_path = tmp_path / "config.json"
    small_config(total_steps=10_000).save(config_path)
    loaded = TrainConfig.load(config_path)
    assert loaded == small_config(total_steps=10_000)
    out = tmp_path / "run"
    assert main(["train", "--config", str(config_path), "--out", str(out), "--quiet"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["env_steps"] >= 10_000
    for name in (CHECKPOINT_NAME, MODEL_NAME, CARD_NAME, "config.json", "progress.csv"):
        assert (out / name).exists(), name
    assert (out / "tensorboard").is_dir() and any((out / "tensorboard").iterdir())
    header = (out / "progress.csv").read_text(encoding="utf-8").splitlines()[0].split(",")
    assert {"env_steps", "steps_per_s", "episodes", "success_rate", "mean_return", "policy_lag"} <= set(header)
    small_config(total_steps=20_000).save(config_path)
    assert main(["train", "--config", str(config_path), "--out", str(out), "--resume", "--quiet"]) == 0
    assert json.loads(capsys.readouterr().out)["env_steps"] >= 20_000
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"learning_rat": 0.1}), encoding="utf-8")
    assert main(["train", "--config", str(bad), "--out", str(tmp_path / "x")]) == 2
    assert "unknown training settings: learning_rat" in capsys.readouterr().err
    assert main(["train", "--out", str(tmp_path / "nothing"), "--resume"]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_load_model_rejects_missing_card_and_foreign_files(tmp_path):
    with pytest.raises(InputReadError, match="does not exist"):
        load_model(tmp_path / "none.safetensors")
    fake = tmp_path / MODEL_NAME
    fake.write_bytes(b"not safetensors")
    with pytest.raises(InputReadError, match="card"):
        load_model(fake)
    (tmp_path / CARD_NAME).write_text(json.dumps({"config": small_config().to_dict()}), encoding="utf-8")
    with pytest.raises(InputReadError, match="cannot load model"):
        load_model(fake)


@pytest.mark.parametrize("ndim", [2, 3])
def test_sequence_forward_matches_step_by_step(ndim):
    from CatheterRLPlannerLib.model.network import ActorCritic
    torch.manual_seed(0)
    env_config = EnvConfig(ndim=ndim).resolved()
    network = ActorCritic(env_config)
    steps, batch = 4, 5
    patch = torch.rand((steps, batch) + network.patch_shape)
    vector = torch.rand(steps, batch, env_config.vector_size)
    mask = torch.rand(steps, batch, env_config.action_count) > 0.3
    mask[..., 0] = True
    done = torch.rand(steps - 1, batch) > 0.6
    state = (torch.rand(batch, network.lstm_size), torch.rand(batch, network.lstm_size))
    logits, values = network.forward_sequence(patch, vector, mask, state, done)
    h, c = state
    for t in range(steps):
        step_logits, step_value, (h, c) = network(patch[t], vector[t], mask[t], (h, c))
        torch.testing.assert_close(logits[t], step_logits)
        torch.testing.assert_close(values[t], step_value)
        if t < steps - 1:
            keep = (~done[t]).float().unsqueeze(1)
            h, c = h * keep, c * keep


def test_a_resumed_runs_progress_log_drops_the_rows_after_its_checkpoint(tmp_path):
    from CatheterRLPlannerLib.training.progress import append_row, trim_rows

    path = tmp_path / "progress.csv"
    for steps in (1000, 2000, 3000):
        append_row(path, {"env_steps": steps, "success_rate": steps / 1e4})
    trim_rows(path, 2000)
    lines = path.read_text(encoding="utf-8").splitlines()
    assert lines == ["env_steps,success_rate", "1000,0.1", "2000,0.2"]
    trim_rows(tmp_path / "absent.csv", 0)                  # nothing logged yet: nothing to trim
    assert not (tmp_path / "absent.csv").exists()
