"""The actor-critic network of Fig. 2B: convolutions, an LSTM, a softmax actor and a linear critic.

Input: ``patch`` (B, 3, S, S) in 2D or (B, 3, S, S, S) in 3D (the egocentric patch or the paper's
frame) and ``vector`` (B, V). The convolutions are followed by a fully connected layer, then the
MC-dropout layer used as the Bayesian approximator (its rate is an argument, annealed by the
trainer), then an LSTM cell. The actor's logits are masked to the admissible moves before the
softmax; the policy is ``softmax(logits / temperature)``.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from .config import NetworkConfig
from ..rl.env_base import EnvConfig

NEG_INF = -1e9


def _conv_stack(ndim: int, channels: tuple[int, int], side: int, frame: bool) -> nn.Sequential:
    Conv = nn.Conv2d if ndim == 2 else nn.Conv3d
    if frame and side >= 32:
        # A whole-map frame: wide strided kernels first (as Atari-style GA3C networks).
        return nn.Sequential(Conv(3, channels[0], 8 if ndim == 2 else 4, stride=4 if ndim == 2 else 2), nn.ReLU(),
                             Conv(channels[0], channels[1], 4 if ndim == 2 else 3, stride=2), nn.ReLU())
    return nn.Sequential(Conv(3, channels[0], 3, stride=2, padding=1), nn.ReLU(),
                         Conv(channels[0], channels[1], 3, stride=2, padding=1), nn.ReLU())


class ActorCritic(nn.Module):
    def __init__(self, env_config: EnvConfig, network_config: NetworkConfig | None = None):
        super().__init__()
        env_config = env_config.resolved()
        network_config = network_config or NetworkConfig()
        self.env_config = env_config
        self.network_config = network_config
        ndim = env_config.ndim
        frame = env_config.observation == "frame"
        side = env_config.frame_size if frame else 2 * env_config.patch_radius + 1
        self.patch_shape = (3,) + (side,) * ndim
        self.conv = _conv_stack(ndim, tuple(network_config.conv_channels), side, frame)
        with torch.no_grad():
            self.conv_size = self.conv(torch.zeros((1,) + self.patch_shape)).numel()
        self.fc = nn.Linear(self.conv_size + env_config.vector_size, network_config.fc_size)
        self.lstm = nn.LSTMCell(network_config.fc_size, network_config.lstm_size)
        # The heads see the LSTM output and, through a skip connection, the current features: the
        # memory adds context without being the only path from the observation to the action.
        head_size = network_config.lstm_size + network_config.fc_size
        self.actor = nn.Linear(head_size, env_config.action_count)
        self.critic = nn.Linear(head_size, 1)
        self.action_scorer = None
        if network_config.action_feature_head and env_config.action_space == "steer":
            # The vector's per-bend look-ahead and aim (rl.steer_env, rl.ramped_env): (B, A) each.
            self.bend_features_at = env_config.bend_features_index
            self.action_scorer = nn.Sequential(nn.Linear(2, 16), nn.ReLU(), nn.Linear(16, 1))
        # Running mean and standard deviation of the returns: the critic predicts normalised values,
        # so the tanh-bounded LSTM never has to saturate to reach returns of -100 or so.
        self.register_buffer("return_mean", torch.zeros(()))
        self.register_buffer("return_var", torch.ones(()))
        self.register_buffer("return_count", torch.zeros(()))
        nn.init.orthogonal_(self.actor.weight, gain=0.01)
        nn.init.zeros_(self.actor.bias)
        self.lstm_size = network_config.lstm_size

    def initial_state(self, batch: int) -> tuple[torch.Tensor, torch.Tensor]:
        zeros = torch.zeros(batch, self.lstm_size)
        return zeros, zeros.clone()

    def forward(self, patch: torch.Tensor, vector: torch.Tensor, mask: torch.Tensor,
                state: tuple[torch.Tensor, torch.Tensor], dropout: float = 0.0
                ) -> tuple[torch.Tensor, torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        """(B, ...) -> masked logits (B, A), value (B,), new LSTM state."""
        logits, head, state = self.step_encoded(self.encode_patch(patch), vector, mask, state, dropout=dropout)
        return logits, self.critic(head).squeeze(1), state

    def encode_patch(self, patch: torch.Tensor) -> torch.Tensor:
        """(B, ...) patch -> (B, fc_size): the convolutions and the patch's share of the fully
        connected layer, before its bias. A planner keeps them: the patch is a function of the
        cell and the target, which many rollouts of one plan share."""
        return F.linear(self.conv(patch).flatten(1), self.fc.weight[:, :self.conv_size])

    def step_encoded(self, encoding: torch.Tensor, vector: torch.Tensor, mask: torch.Tensor,
                     state: tuple[torch.Tensor, torch.Tensor], dropout: float = 0.0,
                     keep: torch.Tensor | None = None
                     ) -> tuple[torch.Tensor, torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        """One step from :meth:`encode_patch`'s (B, fc_size) -> masked logits (B, A), the heads'
        input (B, lstm + fc) and the new LSTM state. MC dropout either at rate ``dropout`` or with
        the given scaled ``keep`` mask (B, fc_size) (a planner draws its own, per rollout)."""
        hidden = F.relu(encoding + F.linear(vector, self.fc.weight[:, self.conv_size:], self.fc.bias))
        if keep is not None:
            hidden = hidden * keep
        elif dropout > 0:
            hidden = F.dropout(hidden, p=dropout, training=True)
        h, c = self.lstm(hidden, state)
        head = torch.cat([h, hidden], dim=1)
        logits = self.with_bend_scores(self.actor(head), vector).masked_fill(~mask, NEG_INF)
        return logits, head, (h, c)

    def with_bend_scores(self, logits: torch.Tensor, vector: torch.Tensor) -> torch.Tensor:
        """(..., A) logits plus the shared per-bend score of (look-ahead, aim), when the head is on."""
        if self.action_scorer is None:
            return logits
        actions = logits.shape[-1]
        start = self.bend_features_at
        features = torch.stack([vector[..., start:start + actions], vector[..., start + actions:start + 2 * actions]],
                               dim=-1)                                                    # (..., A, 2)
        return logits + self.action_scorer(features).squeeze(-1)

    def forward_sequence(self, patch: torch.Tensor, vector: torch.Tensor, mask: torch.Tensor,
                         state: tuple[torch.Tensor, torch.Tensor], done: torch.Tensor, dropout: float = 0.0
                         ) -> tuple[torch.Tensor, torch.Tensor]:
        """A whole segment: (S, B, ...) inputs, LSTM reset after step t where ``done[t]`` (S-1, B).

        The convolutions, the fully connected layer and the heads run once on all S x B states; only
        the LSTM steps through time. Returns masked logits (S, B, A) and values (S, B).
        """
        steps, batch = patch.shape[0], patch.shape[1]
        features = self.conv(patch.reshape((steps * batch,) + patch.shape[2:])).flatten(1)
        hidden = F.relu(self.fc(torch.cat([features, vector.reshape(steps * batch, -1)], dim=1)))
        if dropout > 0:
            hidden = F.dropout(hidden, p=dropout, training=True)
        hidden = hidden.reshape(steps, batch, -1)
        h, c = state
        outputs = []
        for t in range(steps):
            h, c = self.lstm(hidden[t], (h, c))
            outputs.append(h)
            if t < steps - 1:
                keep = (~done[t]).float().unsqueeze(1)
                h, c = h * keep, c * keep
        head = torch.cat([torch.stack(outputs), hidden], dim=2)
        logits = self.with_bend_scores(self.actor(head), vector).masked_fill(~mask, NEG_INF)
        return logits, self.critic(head).squeeze(2)

    def denormalise(self, value: torch.Tensor) -> torch.Tensor:
        return value * self.return_var.sqrt() + self.return_mean

    def normalise(self, returns: torch.Tensor) -> torch.Tensor:
        return (returns - self.return_mean) / self.return_var.sqrt()

    @torch.no_grad()
    def update_return_statistics(self, returns: torch.Tensor, decay: float = 0.99) -> None:
        # The first batch sets the statistics outright: starting from (0, 1) would hand the critic
        # targets of -100 before the averages catch up, and saturate the LSTM on the way.
        weight = 1.0 if self.return_count.item() == 0 else 1.0 - decay
        self.return_mean.mul_(1 - weight).add_(weight * returns.mean())
        self.return_var.mul_(1 - weight).add_(weight * (returns - self.return_mean).pow(2).mean()).clamp_(min=1e-4)
        self.return_count.add_(1)

    def parameter_count(self) -> int:
        return sum(p.numel() for p in self.parameters())
