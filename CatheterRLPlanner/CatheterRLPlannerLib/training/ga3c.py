"""GA3C (Babaeizadeh et al. 2017), as in NVlabs/GA3C: the server that runs agents, a predictor and a trainer.

The roles are separate modules, as NVlabs' ProcessAgent, ThreadPredictor and ThreadTrainer:

* **Agents** (:mod:`.agent`) are processes. Each steps a batch of environments (:func:`..rl.environments.make_env`: cell moves
  or bounded-curvature steering), sends a prediction request on its own pipe and waits for the
  actions, and after ``t_max`` steps hands the segment to the trainer. Observations, actions and
  rewards live in shared memory, so the pipes carry only small messages.
* The **predictor** thread (:mod:`.predictor`) batches the requests of several agents into one forward pass (MC dropout
  at the annealed rate, Boltzmann sampling at the annealed temperature, masked to admissible moves)
  and keeps every environment's LSTM state, reset with ``(1 - done)`` at each step.
* The **trainer** thread (:mod:`.trainer`) replays each segment through the LSTM from the segment's stored initial
  state and minimises the A3C losses: n-step returns bootstrapped from V at non-terminal states,
  value loss (eq. 6), policy loss with entropy (eq. 7), gradient-norm clipping.

Two of NVlabs' flaws are avoided on purpose: the terminal transition's reward is part of the return
(their issue #31 drops it, which loses the +kw goal reward), and rewards are never clipped. A
truncated episode is bootstrapped as terminal (its final observation is replaced by the next
episode's first one on auto-reset); episodes rarely reach the step limit once the agent learns.

Robustness: an agent process that dies is restarted with a fresh environment batch (stale messages
of the dead one are recognised by a generation number and dropped). Agents share no lock, queue or
event with each other, so a killed one cannot leave the others blocked (see :mod:`.agent`). Every
wait has a timeout and every join a limit, so shutdown never hangs. Checkpoints hold the model, the optimiser, the
counters, the random generators, and every agent's environments and LSTM states at a segment
boundary, so ``resume`` continues the same episodes from the same step. This module is the
server: it starts and restarts the agents, runs the two threads, logs, checkpoints and exports.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from .. import __version__
from ..errors import InputReadError, PlannerInputError, TrainingFailedError
from ..io_utils import atomic_path, write_json_atomic
from .config import TrainConfig
from .progress import PROGRESS_NAME, append_row, trim_rows
from ..model.model_io import CARD_NAME, MODEL_FORMAT, MODEL_NAME, save_model_weights
from ..model.network import ActorCritic
from ..rl.env_base import EnvConfig
from ..rl.environments import make_env, state_specs
from .agent import SharedArrays, agent_main, buffer_specs
from .maps import describe_maps, holdout_maps, training_maps
from .predictor import Predictor
from .trainer import LOSS_FIELDS, Trainer

JOIN_TIMEOUT_S = 5.0
CHECKPOINT_NAME = "checkpoint.pt"
# Agents that die this many times in a row without a single environment step in between are not
# unlucky but broken (bad maps, an import error): the run stops instead of restarting them forever.
MAX_RESTARTS_WITHOUT_PROGRESS = 3


# --------------------------------------------------------------------------------------------
# Returns and statistics
# --------------------------------------------------------------------------------------------
@dataclass
class RunningStats:
    window: int = 1000
    returns: list = field(default_factory=list)
    lengths: list = field(default_factory=list)
    successes: list = field(default_factory=list)
    episodes: int = 0

    def add(self, returns, lengths, successes) -> None:
        self.returns = (self.returns + list(returns))[-self.window:]
        self.lengths = (self.lengths + list(lengths))[-self.window:]
        self.successes = (self.successes + list(successes))[-self.window:]
        self.episodes += len(returns)

    def summary(self) -> dict:
        mean = lambda values: float(np.mean(values)) if values else float("nan")
        return {"episodes": self.episodes, "success_rate": mean(self.successes), "mean_return": mean(self.returns),
                "mean_length": mean(self.lengths)}


def linear_schedule(start: float, end: float, step: int, anneal_steps: int) -> float:
    """A value annealed linearly from ``start`` to ``end`` over ``anneal_steps`` environment steps."""
    fraction = min(1.0, step / max(1, anneal_steps))
    return start + (end - start) * fraction


def code_version() -> str:
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=5,
                                cwd=Path(__file__).resolve().parent).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit = ""
    return f"{__version__}+{commit}" if commit else __version__


# --------------------------------------------------------------------------------------------
# The trainer
# --------------------------------------------------------------------------------------------
class GA3C:
    """Runs training into ``run_dir``: checkpoints, logs, the model and its card."""

    def __init__(self, config: TrainConfig, run_dir: str | os.PathLike, resume: bool = False,
                 progress: bool = True, grids=None, ray_address: str | None = None):
        """``ray_address``: run the agents as Ray actors (:mod:`.ray_agents`) on a local instance
        (``"local"``) or on the cluster at that address; None runs them as processes of this machine."""
        self.config = config.validate()
        self.ray_address = ray_address
        if ray_address is not None:           # a bad address fails here, before anything is written
            from .. import cluster

            self.ray_info = cluster.connect(ray_address)
        self.run_dir = Path(run_dir)
        self.progress = progress
        self.env_config = config.env.resolved()
        self.grids = list(grids) if grids is not None else training_maps(config)
        # The agents build their environments from these maps: find a map they cannot use here,
        # as one clear error, not as agent processes dying one after another.
        make_env(self.grids, 1, self.env_config, seed=0)
        torch.set_num_threads(max(1, config.torch_threads))
        torch.manual_seed(config.seed)
        self.network = ActorCritic(self.env_config, config.network)
        if config.optimizer == "adam":
            self.optimizer = torch.optim.Adam(self.network.parameters(), lr=config.learning_rate, eps=config.optimizer_eps)
        else:
            self.optimizer = torch.optim.RMSprop(self.network.parameters(), lr=config.learning_rate,
                                                 alpha=config.rmsprop_alpha, eps=config.optimizer_eps)
        self.sampler = torch.Generator().manual_seed(config.seed + 1)
        self.lock = threading.Lock()
        self.stop_event = threading.Event()
        self.counters = {"env_steps": 0, "updates": 0, "wall_time_s": 0.0, "agent_restarts": 0, "resumes": 0,
                         "predictions": 0, "predicted_states": 0, "trained_segments": 0, "trained_samples": 0}
        self.stats = RunningStats()
        self.best = {"success_rate": -1.0, "env_steps": 0, "state": None}
        self.loss_stats: dict = dict.fromkeys(LOSS_FIELDS, math.nan)
        self.lag_sum = 0.0
        self.lag_count = 0
        self.n_envs = config.envs_per_agent
        self.hidden = [self.network.initial_state(self.n_envs) for _ in range(config.agents)]
        self.segment_state = [self.network.initial_state(self.n_envs) for _ in range(config.agents)]
        self.boundary: list[dict | None] = [None] * config.agents
        self.restore_env = [False] * config.agents
        self.generation = [0] * config.agents
        self.pred_update = np.zeros((config.agents, config.t_max), np.int64)
        self.step_temperature = np.ones((config.agents, config.t_max), np.float32)
        self.step_dropout = np.zeros((config.agents, config.t_max), np.float32)
        self.buffers = [SharedArrays(buffer_specs(self.env_config, self.n_envs, config.t_max))
                        for _ in range(config.agents)]
        # A checkpoint being written when the last run was killed is a partial file: never a checkpoint.
        for partial in self.run_dir.glob(".checkpoint-*.pt") if self.run_dir.is_dir() else ():
            partial.unlink(missing_ok=True)
        try:
            if resume:
                self._load_checkpoint()
                trim_rows(self.run_dir / PROGRESS_NAME, self.counters["env_steps"])
            elif (self.run_dir / CHECKPOINT_NAME).exists():
                raise PlannerInputError(f"'{self.run_dir}' already holds a training run; use --resume to continue "
                                        "it or choose another --out")
        except BaseException:
            for buffers in self.buffers:          # a refused run leaves no shared memory behind
                buffers.close(unlink=True)
            raise

    # --- schedules --------------------------------------------------------------------------
    def temperature(self) -> float:
        c = self.config
        return linear_schedule(c.temperature_start, c.temperature_end, self.counters["env_steps"], c.anneal_steps)

    def dropout(self) -> float:
        c = self.config
        return linear_schedule(c.dropout_start, c.dropout_end, self.counters["env_steps"], c.anneal_steps)

    # --- agents -----------------------------------------------------------------------------
    def env_snapshot(self, buffers) -> dict[str, np.ndarray]:
        return {name: buffers[f"env_{name}"].copy() for name in state_specs(self.env_config)}

    def _start_agent(self, agent_id: int) -> None:
        generation = self.generation[agent_id]
        seed = (self.config.seed * 1_000_003 + agent_id * 10_007 + generation * 101 + self.counters["resumes"] * 7919
                ) * self.n_envs
        if self.ray_address is not None:
            self._start_ray_agent(agent_id, generation, seed)
        else:
            self._start_agent_process(agent_id, generation, seed)
        self.restore_env[agent_id] = False

    def _start_agent_process(self, agent_id: int, generation: int, seed: int) -> None:
        context = mp.get_context("spawn")
        self.reply_queues[agent_id] = context.Queue()
        request_pipe, request_sender = context.Pipe(duplex=False)
        segment_pipe, segment_sender = context.Pipe(duplex=False)
        process = context.Process(
            target=agent_main, name=f"ga3c-agent-{agent_id}",
            args=(agent_id, generation, self.grids, self.env_config, self.n_envs, self.config.t_max, seed,
                  self.buffers[agent_id].names, request_sender, self.reply_queues[agent_id], segment_sender,
                  self.agent_stop, self.restore_env[agent_id], os.getpid()), daemon=True)
        process.start()
        # Only the agent holds the sending ends, so its death reads as end-of-file here.
        request_sender.close()
        segment_sender.close()
        self.request_pipes[agent_id], self.segment_pipes[agent_id] = request_pipe, segment_pipe
        self.processes[agent_id] = process

    def _start_ray_agent(self, agent_id: int, generation: int, seed: int) -> None:
        from .ray_agents import RayAgent, new_agent_channels

        request_pipe, request_sender, segment_pipe, segment_sender, replies = new_agent_channels()
        env_state = self.env_snapshot(self.buffers[agent_id]) if self.restore_env[agent_id] else None
        agent = RayAgent(agent_id, generation, self._grids_ref, self.env_config, self.n_envs, self.config.t_max, seed,
                         self.buffers[agent_id], request_sender, replies, segment_sender, self.agent_stop, env_state,
                         self._cpus_per_agent)
        self.reply_queues[agent_id] = replies
        self.request_pipes[agent_id], self.segment_pipes[agent_id] = request_pipe, segment_pipe
        self.processes[agent_id] = agent
        agent.start()

    def _restart_dead_agents(self) -> None:
        for agent_id, process in enumerate(self.processes):
            if process is not None and not process.is_alive() and not self.stop_event.is_set():
                if self.counters["env_steps"] == self._steps_at_restart:
                    self._restarts_without_progress += 1
                else:
                    self._restarts_without_progress = 1
                self._steps_at_restart = self.counters["env_steps"]
                if self._restarts_without_progress > MAX_RESTARTS_WITHOUT_PROGRESS * self.config.agents:
                    raise TrainingFailedError(f"the agent processes keep dying without taking a step "
                                              f"({self._restarts_without_progress} restarts in a row); no model was "
                                              "exported")
                self.generation[agent_id] += 1
                self.counters["agent_restarts"] += 1
                with self.lock:
                    self.hidden[agent_id] = self.network.initial_state(self.n_envs)
                    self.buffers[agent_id]["prev_done"][:] = True
                self._start_agent(agent_id)

    # --- checkpoints -------------------------------------------------------------------------
    def _checkpoint_payload(self) -> dict:
        agents = {}
        for agent_id, boundary in enumerate(self.boundary):
            if boundary is None:       # no segment finished yet: the agent starts afresh on resume
                continue
            agents[str(agent_id)] = {
                "env": {name: torch.from_numpy(values.view(np.int64) if values.dtype == np.uint64 else values)
                        for name, values in boundary["env"].items()},
                "h": boundary["h"], "c": boundary["c"], "prev_done": torch.from_numpy(boundary["prev_done"])}
        return {"format": 1, "config": json.dumps(self.config.to_dict()), "model": self.network.state_dict(),
                "optimizer": self.optimizer.state_dict(), "counters": dict(self.counters),
                "torch_rng": torch.get_rng_state(), "sampler_rng": self.sampler.get_state(),
                "running_stats": json.dumps({"returns": self.stats.returns, "lengths": self.stats.lengths,
                                             "successes": self.stats.successes, "episodes": self.stats.episodes}),
                "agents": agents, "code_version": code_version()}

    def save_checkpoint(self) -> Path:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        with self.lock:
            payload = self._checkpoint_payload()
        path = self.run_dir / CHECKPOINT_NAME
        with atomic_path(path) as tmp:
            torch.save(payload, tmp)
        return path

    def _load_checkpoint(self) -> None:
        path = self.run_dir / CHECKPOINT_NAME
        if not path.exists():
            raise InputReadError(f"nothing to resume: '{path}' does not exist")
        if not path.is_file():
            raise InputReadError(f"checkpoint '{path}' is not a regular file")
        try:
            payload = torch.load(path, weights_only=True)
        except Exception as error:  # a truncated or foreign file; never retried with unpickling
            if "weights_only" in str(error) or "Unsupported global" in str(error):
                reason = "it holds Python objects, not only tensors and numbers, and is not unpickled"
            else:
                reason = str(error).strip().splitlines()[0][:200] if str(error).strip() else type(error).__name__
            raise InputReadError(f"cannot load checkpoint '{path}' ({reason})") from None
        try:
            self._restore(payload)
        except (KeyError, TypeError, ValueError, AttributeError, IndexError, RuntimeError, json.JSONDecodeError) as error:
            raise InputReadError(f"checkpoint '{path}' is not a checkpoint of this trainer "
                                 f"({type(error).__name__}: {str(error).splitlines()[0][:160] if str(error) else ''})"
                                 ) from None

    def _restore(self, payload: dict) -> None:
        if not isinstance(payload, dict):
            raise TypeError(f"a checkpoint is a dictionary, got {type(payload).__name__}")
        saved = TrainConfig.from_dict(json.loads(payload["config"]))
        for name in ("agents", "envs_per_agent", "t_max", "env", "network"):
            if getattr(saved, name) != getattr(self.config, name):
                raise PlannerInputError(f"the checkpoint was trained with a different '{name}'; resume with the "
                                        "run's own config.json")
        self.network.load_state_dict(payload["model"])
        self.optimizer.load_state_dict(payload["optimizer"])
        self.counters.update(payload["counters"])
        self.counters["resumes"] += 1
        torch.set_rng_state(payload["torch_rng"])
        self.sampler.set_state(payload["sampler_rng"])
        stats = json.loads(payload["running_stats"])
        self.stats = RunningStats(returns=stats["returns"], lengths=stats["lengths"], successes=stats["successes"],
                                  episodes=stats["episodes"])
        for agent_id, saved_agent in payload["agents"].items():
            agent_id = int(agent_id)
            buffers = self.buffers[agent_id]
            for name, (_, dtype) in state_specs(self.env_config).items():
                values = saved_agent["env"][name].numpy()       # uint64 arrays are saved as int64 views
                buffers[f"env_{name}"][:] = values.view(np.uint64) if dtype == "uint64" else values
            buffers["prev_done"][:] = saved_agent["prev_done"].numpy()
            self.hidden[agent_id] = (saved_agent["h"].clone(), saved_agent["c"].clone())
            self.boundary[agent_id] = {"h": saved_agent["h"].clone(), "c": saved_agent["c"].clone(),
                                       "prev_done": saved_agent["prev_done"].numpy().copy(),
                                       "env": self.env_snapshot(buffers)}
            self.restore_env[agent_id] = True
        self.resumed_from_step = int(self.counters["env_steps"])

    # --- logging ------------------------------------------------------------------------------
    def _log(self, writer, csv_path: Path, elapsed_s: float, window_steps: int, window_s: float) -> dict:
        stats = self.stats.summary()
        row = {"wall_time_s": round(self.counters["wall_time_s"] + elapsed_s, 2),
               "env_steps": self.counters["env_steps"], "updates": self.counters["updates"],
               "steps_per_s": round(window_steps / max(window_s, 1e-9), 1),
               "episodes": stats["episodes"], "success_rate": stats["success_rate"],
               "mean_return": stats["mean_return"], "mean_length": stats["mean_length"],
               "policy_lag": self.lag_sum / max(self.lag_count, 1),
               "predictor_batch": self.counters["predicted_states"] / max(self.counters["predictions"], 1),
               "trainer_batch": self.config.segments_per_update * self.n_envs * self.config.t_max,
               "temperature": self.temperature(), "dropout": self.dropout(),
               "agent_restarts": self.counters["agent_restarts"], **self.loss_stats}
        append_row(csv_path, row)
        if writer is not None:
            for key, value in row.items():
                if isinstance(value, (int, float)) and key != "wall_time_s" and math.isfinite(value):
                    writer.add_scalar(f"train/{key}", value, self.counters["env_steps"])
            writer.flush()
        # Keep the weights of the best training window: late policy collapse must not ship.
        if stats["episodes"] >= self.stats.window and stats["success_rate"] >= self.best["success_rate"]:
            with self.lock:
                self.best = {"success_rate": stats["success_rate"], "env_steps": self.counters["env_steps"],
                             "state": {k: v.detach().clone() for k, v in self.network.state_dict().items()}}
        if self.progress:
            total = self.config.total_steps
            line = (f"[{row['env_steps']:>11,}/{total:,} steps] {row['steps_per_s']:>9,.0f} steps/s | episodes "
                    f"{row['episodes']:,} | success {row['success_rate']:.1%} | return {row['mean_return']:.1f} | "
                    f"lag {row['policy_lag']:.2f}")
            end = "\r" if sys.stderr.isatty() else "\n"
            print(line, end=end, file=sys.stderr, flush=True)
        return row

    # --- the run -------------------------------------------------------------------------------
    def train(self, max_seconds: float | None = None) -> dict:
        config = self.config
        self.run_dir.mkdir(parents=True, exist_ok=True)
        config.save(self.run_dir / "config.json")
        context = mp.get_context("spawn")
        self.agent_stop = context.RawValue("b", 0)       # lock-free: see the module docstring
        self.request_pipes = [None] * config.agents
        self.segment_pipes = [None] * config.agents
        self.reply_queues = [None] * config.agents
        self.processes = [None] * config.agents
        if self.ray_address is not None:
            from .. import cluster

            self._grids_ref = cluster.ray_module().put(self.grids)
            # One core per agent where the cluster has them; a smaller one shares its cores.
            self._cpus_per_agent = max(0.01, min(1.0, self.ray_info["cpus"] / config.agents))
        writer = None
        try:
            from torch.utils.tensorboard import SummaryWriter
            writer = SummaryWriter(str(self.run_dir / "tensorboard"))
        except ImportError:
            pass
        stop_reason = "total steps reached"
        previous_handlers = {}
        interrupted = {"signal": None}

        def on_signal(signum, _frame):
            interrupted["signal"] = signum

        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):
                previous_handlers[signum] = signal.signal(signum, on_signal)
        started = time.perf_counter()
        self._steps_at_restart, self._restarts_without_progress = -1, 0
        threads = [threading.Thread(target=Predictor(self).run, name="ga3c-predictor", daemon=True),
                   threading.Thread(target=Trainer(self).run, name="ga3c-trainer", daemon=True)]
        try:
            for agent_id in range(config.agents):
                self._start_agent(agent_id)
            for thread in threads:
                thread.start()
            last_log = last_checkpoint = time.perf_counter()
            last_steps = self.counters["env_steps"]
            while self.counters["env_steps"] < config.total_steps:
                time.sleep(0.05)
                if interrupted["signal"] is not None:
                    stop_reason = f"signal {signal.Signals(interrupted['signal']).name}"
                    break
                if max_seconds is not None and time.perf_counter() - started >= max_seconds:
                    stop_reason = "time limit reached"
                    break
                if not all(thread.is_alive() for thread in threads):
                    stop_reason = "a training thread failed"
                    break
                self._restart_dead_agents()
                now = time.perf_counter()
                if now - last_log >= config.log_seconds:
                    self._log(writer, self.run_dir / PROGRESS_NAME, now - started,
                              self.counters["env_steps"] - last_steps, now - last_log)
                    last_log, last_steps = now, self.counters["env_steps"]
                if now - last_checkpoint >= config.checkpoint_minutes * 60:
                    self._stamp_time(started)
                    self.save_checkpoint()
                    last_checkpoint = now
        finally:
            self.stop_event.set()
            self.agent_stop.value = 1
            for thread in threads:
                if thread.ident is not None:          # an agent that failed to start leaves them unstarted
                    thread.join(timeout=JOIN_TIMEOUT_S)
            self._stop_agents()
            self._stamp_time(started)
            for signum, handler in previous_handlers.items():
                signal.signal(signum, handler)
            if sys.exc_info()[0] is not None:          # a failed run leaves no shared memory either
                for buffers in self.buffers:
                    buffers.close(unlink=True)
        if self.progress and sys.stderr.isatty():
            print(file=sys.stderr)
        if stop_reason == "a training thread failed" or self.counters["env_steps"] == 0:
            for buffers in self.buffers:
                buffers.close(unlink=True)
            why = stop_reason if self.counters["env_steps"] else "no step was trained"
            raise TrainingFailedError(f"training failed ({why}); no model was exported")
        row = self._log(writer, self.run_dir / PROGRESS_NAME, 0.0, 0, 1.0)
        self.save_checkpoint()
        summary = {"stop_reason": stop_reason, "agents_as": "ray actors" if self.ray_address is not None else "processes",
                   **self.counters, **{k: row[k] for k in
                   ("success_rate", "mean_return", "mean_length", "policy_lag", "predictor_batch", "trainer_batch")}}
        self.export_model(summary)
        if writer is not None:
            writer.close()
        for buffers in self.buffers:
            buffers.close(unlink=True)
        return summary

    def _stamp_time(self, started: float) -> None:
        now = time.perf_counter()
        self.counters["wall_time_s"] += now - getattr(self, "_time_mark", started)
        self._time_mark = now

    def _stop_agents(self) -> None:
        deadline = time.perf_counter() + JOIN_TIMEOUT_S
        for process in self.processes:
            if process is not None:
                process.join(timeout=max(0.1, deadline - time.perf_counter()))
        for process in self.processes:
            if process is not None and process.is_alive():
                process.kill()
                process.join(timeout=1.0)
        # An agent is a process (its reply queue has a feeder thread to release) or a Ray agent
        # (a thread whose actor outlives it, so the actor is ended too).
        for process, replies in zip(self.processes, self.reply_queues):
            if isinstance(process, mp.process.BaseProcess):
                if replies is not None:
                    replies.cancel_join_thread()
                    replies.close()
            elif process is not None:
                process.kill()
        for pipe in self.request_pipes + self.segment_pipes:
            if pipe is not None:
                pipe.close()

    # --- the shipped model ---------------------------------------------------------------------
    def export_model(self, summary: dict) -> Path:
        path = self.run_dir / MODEL_NAME
        final_state = {name: tensor.detach().clone() for name, tensor in self.network.state_dict().items()}
        selected = "final weights"
        if self.best["state"] is not None and self.best["success_rate"] > summary.get("success_rate", -1.0):
            self.network.load_state_dict(self.best["state"])
            selected = (f"best training window: success {self.best['success_rate']:.3f} at step "
                        f"{self.best['env_steps']}")
        save_model_weights(self.network, path)
        evaluation = {}
        holdout = holdout_maps(self.config)
        if holdout and self.config.eval_episodes > 0:
            evaluation = evaluate_policy(self.network, holdout, self.env_config, self.config.eval_episodes,
                                         seed=self.config.seed + 99)
        card = {"model": MODEL_NAME, "format": MODEL_FORMAT, "code_version": code_version(),
                "config": self.config.to_dict(), "training_maps": describe_maps(self.config),
                "holdout_patient": self.config.holdout_patient if self.config.map_source == "cohort" else None,
                "env_steps": self.counters["env_steps"], "updates": self.counters["updates"],
                "wall_time_s": round(self.counters["wall_time_s"], 1),
                "parameters": self.network.parameter_count(), "weights": selected,
                "final_training_metrics": {k: summary.get(k) for k in ("success_rate", "mean_return", "mean_length")},
                "holdout_evaluation": evaluation}
        write_json_atomic(self.run_dir / CARD_NAME, card)
        self.network.load_state_dict(final_state)   # training state stays the final one (for resume)
        return path


def evaluate_policy(network: ActorCritic, grids, env_config: EnvConfig, episodes: int, seed: int = 0,
                    greedy: bool = True, random_policy: bool = False) -> dict:
    """Success rate of one episode per environment (start/target pairs drawn from the seed)."""
    env = make_env(grids, episodes, env_config, seed=seed, auto_reset=False)
    finished = np.zeros(episodes, bool)
    success = np.zeros(episodes, bool)
    lengths = np.zeros(episodes, np.int64)
    h, c = network.initial_state(episodes)
    rng = np.random.default_rng(seed)
    for _ in range(env.max_steps):
        if random_policy:
            actions = (rng.random(env.action_mask.shape) * env.action_mask).argmax(axis=1)
        else:
            with torch.no_grad():
                logits, _, (h, c) = network(torch.from_numpy(env.patch), torch.from_numpy(env.vector),
                                            torch.from_numpy(env.action_mask), (h, c))
            if greedy:
                actions = logits.argmax(dim=1).numpy()
            else:
                actions = torch.multinomial(torch.softmax(logits, 1), 1).squeeze(1).numpy()
        _, _, terminated, truncated, _ = env.step(actions)
        newly = ~finished & (terminated | truncated)
        success[newly] = terminated[newly]
        lengths[newly] = env.steps[newly]
        finished |= newly
        if finished.all():
            break
    return {"episodes": int(episodes), "success_rate": float(success.mean()),
            "mean_length": float(lengths[success].mean()) if success.any() else float("nan"),
            "policy": "random" if random_policy else ("greedy" if greedy else "stochastic")}
