"""The trainer (NVlabs GA3C's ThreadTrainer): A3C updates on batches of the agents' segments.

Each segment (``t_max`` steps of one agent's environment batch) is replayed through the LSTM from
its stored initial state; the losses are the n-step returns bootstrapped from V at non-terminal
states, the value loss (eq. 6), the policy loss with entropy (eq. 7) and gradient-norm clipping.
It runs as a thread of the training process (:class:`.ga3c.GA3C`).
"""

from __future__ import annotations

import numpy as np
import torch
from torch.nn import functional as F

from .agent import QUEUE_TIMEOUT_S, PipeReader

# The trainer's loss columns of progress.csv: NaN until the first update, so every row has them.
LOSS_FIELDS = ("policy_loss", "value_loss", "entropy", "grad_norm")


def n_step_returns(reward: torch.Tensor, done: torch.Tensor, bootstrap_value: torch.Tensor, gamma: float
                   ) -> torch.Tensor:
    """R_t = r_t + gamma (1 - done_t) R_{t+1}, with R_T = V(s_T): (T, B) rewards and dones, (B,) bootstrap.

    The reward of a terminal transition is kept (NVlabs GA3C issue #31 dropped it), V bootstraps
    only where the episode goes on, and nothing is clipped.
    """
    returns = torch.zeros_like(reward)
    running = bootstrap_value
    for t in reversed(range(reward.shape[0])):
        running = reward[t] + gamma * (~done[t]).float() * running
        returns[t] = running
    return returns


class Trainer:
    """One trainer thread's loop over the server's segment queue."""

    def __init__(self, server):
        self.server = server

    def run(self) -> None:
        server = self.server
        pending = []
        reader = PipeReader()
        while not server.stop_event.is_set():
            for agent_id, generation, episode_stats in reader.receive(server.segment_pipes, QUEUE_TIMEOUT_S):
                if generation == server.generation[agent_id]:
                    pending = self.take_segment(agent_id, episode_stats, pending)

    def take_segment(self, agent_id: int, episode_stats: dict, pending: list) -> list:
        """Copy one agent's finished segment out of its buffers, release the agent, and train once
        ``segments_per_update`` segments are pending; returns the segments still pending."""
        server = self.server
        config = server.config
        buffers = server.buffers[agent_id]
        segment = {key: torch.from_numpy(buffers[key].copy()) for key in
                   ("patch", "vector", "mask", "action", "reward", "done")}
        segment["state"] = server.segment_state[agent_id]
        segment["temperature"] = torch.from_numpy(server.step_temperature[agent_id].copy())
        segment["dropout"] = float(server.step_dropout[agent_id].mean())
        segment["pred_update"] = server.pred_update[agent_id].copy()
        # Until released, the agent waits at this segment boundary: its environments, the LSTM state
        # after the segment and the last done flags belong together. Checkpoints save this snapshot.
        h, c = server.hidden[agent_id]
        server.boundary[agent_id] = {"h": h.clone(), "c": c.clone(),
                                   "prev_done": buffers["done"][config.t_max - 1].copy(),
                                   "env": server.env_snapshot(buffers)}
        server.reply_queues[agent_id].put("released")
        server.stats.add(episode_stats["returns"], episode_stats["lengths"], episode_stats["successes"])
        pending.append(segment)
        if len(pending) >= config.segments_per_update:
            self.update(pending)
            pending = []
        return pending


    def update(self, segments: list[dict]) -> None:
        """One gradient step on a batch of segments (each a t_max x n_envs rollout)."""
        server = self.server
        config = server.config
        cat = lambda key: torch.cat([s[key] for s in segments], dim=1)       # env axis is 1
        patch, vector, mask = cat("patch"), cat("vector"), cat("mask")        # (T+1, B, ...)
        action, reward, done = cat("action"), cat("reward"), cat("done")      # (T, B)
        temperature = torch.stack([s["temperature"] for s in segments], dim=1).repeat_interleave(
            server.n_envs, dim=1)                                               # (T, B)
        h = torch.cat([s["state"][0] for s in segments])
        c = torch.cat([s["state"][1] for s in segments])
        dropout = float(np.mean([s["dropout"] for s in segments]))
        t_max = action.shape[0]
        logits_all, values_normalised = server.network.forward_sequence(patch, vector, mask, (h, c), done,
                                                                      dropout=dropout)
        logits = logits_all[:t_max]                                           # (T, B, A)
        values = server.network.denormalise(values_normalised)
        returns = n_step_returns(reward * config.reward_scale, done, values[t_max].detach(), config.gamma)
        advantage = returns - values[:t_max]
        policy_advantage = advantage.detach()
        if config.normalize_advantage:
            policy_advantage = (policy_advantage - policy_advantage.mean()) / (policy_advantage.std() + 1e-8)
        server.network.update_return_statistics(returns)
        # Value loss (eq. 6) on the normalised scale.
        value_error = server.network.normalise(returns) - values_normalised[:t_max]
        log_probabilities = F.log_softmax(logits / temperature.unsqueeze(2), dim=2)
        chosen = log_probabilities.gather(2, action.unsqueeze(2)).squeeze(2)
        entropy = -(log_probabilities.exp() * log_probabilities).sum(dim=2)
        policy_loss = -(chosen * policy_advantage).mean() - config.entropy_beta * entropy.mean()
        value_loss = 0.5 * value_error.pow(2).mean()
        loss = policy_loss + config.value_coefficient * value_loss
        server.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(server.network.parameters(), config.max_grad_norm)
        with server.lock:
            server.optimizer.step()
            server.counters["updates"] += 1
            updates = server.counters["updates"]
        lags = np.concatenate([updates - 1 - s["pred_update"] for s in segments])
        server.lag_sum += float(lags.sum())
        server.lag_count += len(lags)
        samples = t_max * patch.shape[1]
        server.counters["env_steps"] += samples
        server.counters["trained_samples"] += samples
        server.counters["trained_segments"] += len(segments)
        server.loss_stats = dict(zip(LOSS_FIELDS, (float(policy_loss.detach()), float(value_loss.detach()),
                                                   float(entropy.mean().detach()), float(grad_norm))))
