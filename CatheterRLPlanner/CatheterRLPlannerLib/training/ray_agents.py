"""GA3C's agents as Ray actors: rollout workers on any node of a cluster.

An :class:`EnvActor` holds one agent's environment batch wherever Ray places it and steps it on
request. On the learner's node, a :class:`RayAgent` thread runs the agent's loop
(:func:`.agent.run_agent`, the very loop of an agent process) over a :class:`RemoteEnv`, the
actor seen through the batch API. The predictor and the trainer are unchanged: they read the
thread's requests and segments from its own pipes and its observations from its buffers, so they
batch local processes' and remote actors' requests alike.

Each step is one round trip to the actor: the actions go out, and the next observations, the
rewards and the environments' state (for checkpoints) come back. The benchmark
(``Testing/Benchmarks/bench_ray.py``) measures what that costs against agent processes.

A lost actor (its node or process killed) fails the thread's next call; the thread ends and closes
its pipes, and the server restarts the agent as it restarts a dead process: a new actor with fresh
environments (or, after ``--resume``, the checkpointed ones).
"""

from __future__ import annotations

import os
import queue
import threading
from multiprocessing import Pipe

import numpy as np

from .. import cluster
from ..rl.env_base import EnvConfig
from ..rl.environments import make_env
from .agent import QUEUE_TIMEOUT_S, run_agent, set_agent_threads

EPISODE_KEYS = ("episode_return", "episode_length", "episode_success")


class EnvActor:
    """One agent's environment batch in a Ray worker (made an actor by :meth:`RayAgent.start`)."""

    def __init__(self, grids, env_config: EnvConfig, n_envs: int, seed: int, env_state: dict | None = None):
        set_agent_threads()
        self.env = make_env(grids, n_envs, env_config, seed=[seed + i for i in range(n_envs)])
        if env_state is not None:
            self.env.load_state_dict(env_state)

    def _view(self) -> dict:
        env = self.env
        return {"patch": env.patch, "vector": env.vector, "mask": env.action_mask, "state": env.state_dict()}

    def observe(self) -> dict:
        """The current observations and state (before the first step)."""
        return self._view()

    def step(self, actions: np.ndarray) -> dict:
        """One step of the batch: the next observations and state, rewards, end flags and the
        finished episodes' statistics."""
        _, reward, terminated, truncated, info = self.env.step(np.asarray(actions))
        return {**self._view(), "reward": reward, "terminated": terminated, "truncated": truncated,
                "info": {key: info[key] for key in EPISODE_KEYS}}

    def pid(self) -> int:
        return os.getpid()


class RemoteEnv:
    """An :class:`EnvActor` seen through the environment batch API :func:`.agent.run_agent` uses.

    Calls wait in short slices, so that a stop request is honoured while an actor is being placed
    or is slow; a dead actor raises ``ActorLost``.
    """

    class ActorLost(Exception):
        """The actor died (its process or node is gone)."""

    def __init__(self, actor, stop_flag):
        self.actor = actor
        self.stop_flag = stop_flag
        self._take(self._wait(actor.observe.remote()))

    def _wait(self, ref):
        ray = cluster.ray_module()
        while True:
            if self.stop_flag.value:
                raise self.ActorLost("stopping")
            try:
                return cluster.get(ref, timeout_s=QUEUE_TIMEOUT_S)
            except ray.exceptions.GetTimeoutError:
                continue
            except ray.exceptions.RayActorError as error:
                raise self.ActorLost(str(error).splitlines()[0] if str(error) else "actor died") from None

    def _take(self, view: dict) -> None:
        self.patch, self.vector, self.action_mask = view["patch"], view["vector"], view["mask"]
        self._state = view["state"]

    def step(self, actions: np.ndarray):
        out = self._wait(self.actor.step.remote(np.array(actions)))
        self._take(out)
        return None, out["reward"], out["terminated"], out["truncated"], out["info"]

    def state_dict(self) -> dict:
        return self._state


class RayAgent:
    """One GA3C agent whose environments are a Ray actor, with the process interface the server
    uses for its agents (``start``, ``is_alive``, ``join``, ``kill``).

    ``request_sender`` and ``segment_sender`` are the sending ends of the agent's pipes; the thread
    closes them when it ends, so the server reads end-of-file as for a dead process.
    """

    def __init__(self, agent_id: int, generation: int, grids_ref, env_config: EnvConfig, n_envs: int, t_max: int,
                 seed: int, buffers, request_sender, reply_queue, segment_sender, stop_flag, env_state: dict | None,
                 cpus_per_agent: float):
        self.args = (agent_id, generation, t_max, request_sender, reply_queue, segment_sender, stop_flag)
        self.buffers = buffers
        self.actor = cluster.remote(EnvActor, num_cpus=cpus_per_agent, max_restarts=0).remote(
            grids_ref, env_config, n_envs, seed, env_state)
        self.name = f"ga3c-ray-agent-{agent_id}"
        self.error: str | None = None
        self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)

    def _run(self) -> None:
        agent_id, generation, t_max, request_sender, reply_queue, segment_sender, stop_flag = self.args
        try:
            env = RemoteEnv(self.actor, stop_flag)
            run_agent(env, self.buffers, agent_id, generation, t_max, request_sender, reply_queue, segment_sender,
                      stop_flag)
        except Exception as error:     # the actor lost, or its environments failed: the server restarts it
            self.error = f"{type(error).__name__}: {str(error).splitlines()[0] if str(error) else ''}"
        finally:
            request_sender.close()
            segment_sender.close()

    def start(self) -> None:
        self._thread.start()

    def is_alive(self) -> bool:
        return self._thread.is_alive()

    def join(self, timeout: float | None = None) -> None:
        self._thread.join(timeout)

    def kill(self) -> None:
        """End the actor (the thread then ends at its next call)."""
        ray = cluster.ray_module()
        try:
            ray.kill(self.actor, no_restart=True)
        except Exception:           # already gone
            pass

    def actor_pid(self, timeout_s: float = 60.0) -> int:
        """The actor's worker process id (for tests that kill it)."""
        return int(cluster.get(self.actor.pid.remote(), timeout_s=timeout_s))


def new_agent_channels():
    """The pipes (receiving and sending ends) and the reply queue of one thread-run agent."""
    request_pipe, request_sender = Pipe(duplex=False)
    segment_pipe, segment_sender = Pipe(duplex=False)
    return request_pipe, request_sender, segment_pipe, segment_sender, queue.Queue()
