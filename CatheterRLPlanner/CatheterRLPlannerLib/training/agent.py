"""GA3C agents (NVlabs GA3C's ProcessAgent): processes that step environment batches.

Each agent steps a batch of environments (:func:`..rl.environments.make_env`), sends a prediction
request on its own pipe and waits for the actions, and after ``t_max`` steps hands the segment to
the trainer on a second pipe. Observations, actions and rewards live in shared memory
(:class:`SharedArrays`), so the pipes carry only small messages.

Nothing an agent touches is shared with another agent: no queue, no lock, no event. A process
killed while it holds a lock that others share (a ``multiprocessing.Queue``'s write lock, an
``Event``'s condition) leaves them blocked for good, which is how a killed agent once stalled the
whole run. So each agent writes only to its own pipes, which its restart replaces, and reads the
stop request from a lock-free shared byte.
"""

from __future__ import annotations

import contextlib
import os
import pickle
import queue
import signal
import time
from multiprocessing import connection, shared_memory

import numpy as np
import torch

from ..rl.env_base import EnvConfig
from ..rl.environments import make_env, state_specs

QUEUE_TIMEOUT_S = 0.2


# --------------------------------------------------------------------------------------------
# Shared memory: one block per array, attached by name in the agent process
# --------------------------------------------------------------------------------------------
class SharedArrays:
    def __init__(self, specs: dict[str, tuple[tuple[int, ...], str]], names: dict[str, str] | None = None):
        self.specs = specs
        self.blocks: dict[str, shared_memory.SharedMemory] = {}
        self.arrays: dict[str, np.ndarray] = {}
        for key, (shape, dtype) in specs.items():
            size = max(1, int(np.prod(shape)) * np.dtype(dtype).itemsize)
            if names is None:
                block = shared_memory.SharedMemory(create=True, size=size)
            else:
                block = shared_memory.SharedMemory(name=names[key])
            self.blocks[key] = block
            self.arrays[key] = np.ndarray(shape, dtype=dtype, buffer=block.buf)
            if names is None:
                self.arrays[key].fill(0)

    @property
    def names(self) -> dict[str, str]:
        return {key: block.name for key, block in self.blocks.items()}

    def __getitem__(self, key: str) -> np.ndarray:
        return self.arrays[key]

    def close(self, unlink: bool = False) -> None:
        self.arrays.clear()
        for block in self.blocks.values():
            with contextlib.suppress(Exception):
                block.close()
            if unlink:
                with contextlib.suppress(Exception):
                    block.unlink()


def buffer_specs(env_config: EnvConfig, n_envs: int, t_max: int) -> dict:
    config = env_config.resolved()
    side = config.frame_size if config.observation == "frame" else 2 * config.patch_radius + 1
    patch_shape = (3,) + (side,) * config.ndim
    actions = config.action_count
    return {
        "patch": ((t_max + 1, n_envs) + patch_shape, "float32"),
        "vector": ((t_max + 1, n_envs, config.vector_size), "float32"),
        "mask": ((t_max + 1, n_envs, actions), "bool"),
        "action": ((t_max, n_envs), "int64"),
        "reward": ((t_max, n_envs), "float32"),
        "done": ((t_max, n_envs), "bool"),
        "prev_done": ((n_envs,), "bool"),
        **{f"env_{name}": ((n_envs,) + shape, dtype) for name, (shape, dtype) in state_specs(config).items()},
    }


# --------------------------------------------------------------------------------------------
# The server's side of the agents' pipes
# --------------------------------------------------------------------------------------------
class PipeReader:
    """Receives from the agents' pipes for one server thread, skipping the pipes of dead agents.

    A dead agent's pipe reads as end-of-file (or as a message cut short) for ever after; it is
    closed and left out from then on, and the agent's restart brings a new pipe.
    """

    def receive(self, pipes, timeout_s: float) -> list:
        """The messages waiting on ``pipes`` (receiving ends, ``None`` for no agent), waiting at most
        ``timeout_s`` for the first."""
        live = [pipe for pipe in pipes if pipe is not None and not pipe.closed]
        if not live:
            time.sleep(timeout_s)
            return []
        try:
            ready = connection.wait(live, timeout_s)
        except OSError:             # the server closed the pipes while stopping
            return []
        messages = []
        for pipe in ready:
            try:
                while pipe.poll():
                    messages.append(pipe.recv())
            except (EOFError, OSError, pickle.UnpicklingError):
                pipe.close()
        return messages


# --------------------------------------------------------------------------------------------
# Agent process
# --------------------------------------------------------------------------------------------
def die_with_parent(parent_pid: int) -> None:
    """Have the kernel kill this process when its parent dies (Linux ``PR_SET_PDEATHSIG``), so that a
    SIGKILLed trainer leaves no orphaned agents; exit at once if the parent is already gone."""
    import ctypes
    import ctypes.util

    with contextlib.suppress(OSError, AttributeError):
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        pr_set_pdeathsig = 1
        libc.prctl(pr_set_pdeathsig, signal.SIGKILL, 0, 0, 0)
    if os.getppid() != parent_pid:
        os._exit(0)


def agent_main(agent_id: int, generation: int, grids, env_config: EnvConfig, n_envs: int, t_max: int, seed: int,
               shm_names: dict, request_pipe, reply_queue, segment_pipe, stop_flag, restore_env: bool,
               parent_pid: int | None = None) -> None:
    """One agent process (module docstring): its environment batch and :func:`run_agent`'s loop.

    ``request_pipe`` and ``segment_pipe`` are the sending ends of this agent's own pipes;
    ``stop_flag`` is a lock-free shared value (``multiprocessing.RawValue``). The loop ends when the
    flag is set or the parent dies.
    """
    if parent_pid is not None:
        die_with_parent(parent_pid)
    signal.signal(signal.SIGINT, signal.SIG_IGN)        # the main process decides when to stop
    set_agent_threads()
    buffers = SharedArrays(buffer_specs(env_config, n_envs, t_max), shm_names)
    try:
        env = make_env(grids, n_envs, env_config, seed=[seed + i for i in range(n_envs)])
        if restore_env:
            env.load_state_dict({name: buffers[f"env_{name}"] for name in env.STATE_SPECS})
        run_agent(env, buffers, agent_id, generation, t_max, request_pipe, reply_queue, segment_pipe, stop_flag,
                  parent_pid)
    finally:
        buffers.close()


def set_agent_threads() -> None:
    """One thread for numba and torch: an agent's batch steps in microseconds, and a thread pool per
    agent would only steal the cores the trainer and predictor need."""
    import numba
    numba.set_num_threads(1)
    torch.set_num_threads(1)


def run_agent(env, buffers, agent_id: int, generation: int, t_max: int, request_pipe, reply_queue, segment_pipe,
              stop_flag, parent_pid: int | None = None) -> None:
    """The agent's loop over segments, for any environment batch with the batch API (``patch``,
    ``vector``, ``action_mask``, ``step``, ``state_dict``): a local one in an agent process, or a
    Ray actor's seen through :class:`.ray_agents.RemoteEnv`.

    Per step it writes the observation to ``buffers``, asks for actions on ``request_pipe`` and waits
    for "acted" on ``reply_queue``; after ``t_max`` steps it stores the environments' state, sends the
    segment's episode statistics on ``segment_pipe`` and waits for "released". It returns when
    ``stop_flag`` is set, the server closes its pipes, or the parent process is gone.
    """

    def write_observation(slot: int) -> None:
        buffers["patch"][slot] = env.patch
        buffers["vector"][slot] = env.vector
        buffers["mask"][slot] = env.action_mask

    def wait_reply(expected: str) -> bool:
        while not stop_flag.value:
            if parent_pid is not None and os.getppid() != parent_pid:      # where no death signal exists
                return False
            try:
                message = reply_queue.get(timeout=QUEUE_TIMEOUT_S)
            except queue.Empty:
                continue
            if message == expected:
                return True
        return False

    write_observation(0)
    try:
        while not stop_flag.value:
            returns, lengths, successes = [], [], []
            for t in range(t_max):
                request_pipe.send((agent_id, generation, t))
                if not wait_reply("acted"):
                    return
                _, reward, terminated, truncated, info = env.step(buffers["action"][t])
                done = terminated | truncated
                buffers["reward"][t] = reward
                buffers["done"][t] = done
                write_observation(t + 1)
                if done.any():
                    returns.extend(info["episode_return"][done].tolist())
                    lengths.extend(info["episode_length"][done].tolist())
                    successes.extend(info["episode_success"][done].tolist())
            # The environments' state at this segment boundary, for checkpoints.
            for name, values in env.state_dict().items():
                buffers[f"env_{name}"][:] = values
            segment_pipe.send((agent_id, generation, {"returns": returns, "lengths": lengths,
                                                     "successes": successes}))
            if not wait_reply("released"):
                return
            buffers["patch"][0] = buffers["patch"][t_max]
            buffers["vector"][0] = buffers["vector"][t_max]
            buffers["mask"][0] = buffers["mask"][t_max]
            buffers["prev_done"][:] = buffers["done"][t_max - 1]
    except OSError:          # the server closed its ends of the pipes: it is stopping
        return
