"""The predictor (NVlabs GA3C's ThreadPredictor): batches the agents' requests into one forward pass.

It samples every environment's action (Boltzmann at the annealed temperature, MC dropout at the
annealed rate, masked to admissible moves) and keeps every environment's LSTM state, reset with
``(1 - done)`` at each step. It runs as a thread of the training process (:class:`.ga3c.GA3C`),
whose network, queues and shared buffers it uses.
"""

from __future__ import annotations

import torch

from .agent import QUEUE_TIMEOUT_S, PipeReader


class Predictor:
    """One predictor thread's loop over the server's request queue."""

    def __init__(self, server):
        self.server = server

    def run(self) -> None:
        server = self.server
        config = server.config
        reader = PipeReader()
        waiting: list = []
        while not server.stop_event.is_set():
            # Requests beyond one batch wait for the next pass, so look for new ones without waiting.
            waiting += reader.receive(server.request_pipes, 0.0 if waiting else QUEUE_TIMEOUT_S)
            requests, waiting = waiting[:config.predictor_max_batch_agents], waiting[config.predictor_max_batch_agents:]
            requests = [r for r in requests if r[1] == server.generation[r[0]]]
            if not requests:
                continue
            temperature, dropout = server.temperature(), server.dropout()
            patches, vectors, masks, hs, cs = [], [], [], [], []
            for agent_id, _, t in requests:
                buffers = server.buffers[agent_id]
                done_before = buffers["prev_done"] if t == 0 else buffers["done"][t - 1]
                keep = torch.from_numpy(~done_before).float().unsqueeze(1)
                h, c = server.hidden[agent_id]
                h, c = h * keep, c * keep
                if t == 0:
                    server.segment_state[agent_id] = (h.clone(), c.clone())
                patches.append(torch.from_numpy(buffers["patch"][t]))
                vectors.append(torch.from_numpy(buffers["vector"][t]))
                masks.append(torch.from_numpy(buffers["mask"][t]))
                hs.append(h)
                cs.append(c)
            with torch.no_grad(), server.lock:
                logits, _, (h_new, c_new) = server.network(torch.cat(patches), torch.cat(vectors), torch.cat(masks),
                                                         (torch.cat(hs), torch.cat(cs)), dropout=dropout)
                update = server.counters["updates"]
            probabilities = torch.softmax(logits / temperature, dim=1)
            actions = torch.multinomial(probabilities, 1, generator=server.sampler).squeeze(1).numpy()
            for index, (agent_id, generation, t) in enumerate(requests):
                rows = slice(index * server.n_envs, (index + 1) * server.n_envs)
                server.buffers[agent_id]["action"][t] = actions[rows]
                server.hidden[agent_id] = (h_new[rows], c_new[rows])
                server.pred_update[agent_id, t] = update
                server.step_temperature[agent_id, t] = temperature
                server.step_dropout[agent_id, t] = dropout
                if generation == server.generation[agent_id]:
                    server.reply_queues[agent_id].put("acted")
            server.counters["predictions"] += 1
            server.counters["predicted_states"] += len(requests) * server.n_envs

