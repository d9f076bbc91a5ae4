"""Networks of HMARL-CBF (shared by all agents; batch dims ``[..., features]``).

- :class:`SkillActor` — ``π_H(z | o)``: masked categorical over the env's skills.
- :class:`QPParameterActor` — ``Γ_ν(o, z)``: a diagonal Gaussian over the unconstrained QP
  parameters; ``φ = spec.squash(raw)`` maps a sample into ``(0, φ_max]``. Its mean starts at
  the safety layer's default parameters.
- :class:`ValueNet` — critics: the centralised high-level critic takes the global state and
  the agent's own observation (agent-specific global state, as in MAPPO); the low-level critic
  takes the low-level observation.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.distributions import Categorical, Normal


def mlp(inp: int, out: int, hidden: int, out_gain: float = 1.0) -> nn.Sequential:
    net = nn.Sequential(nn.Linear(inp, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(),
                        nn.Linear(hidden, out))
    for layer in net:
        if isinstance(layer, nn.Linear):
            nn.init.orthogonal_(layer.weight, gain=2 ** 0.5)
            nn.init.zeros_(layer.bias)
    nn.init.orthogonal_(net[-1].weight, gain=out_gain)
    return net


class SkillActor(nn.Module):
    def __init__(self, obs_dim: int, n_skills: int, hidden: int):
        super().__init__()
        self.net = mlp(obs_dim, n_skills, hidden, out_gain=0.01)

    def dist(self, obs: torch.Tensor, available: torch.Tensor) -> Categorical:
        """``obs [..., obs_dim]``, ``available [..., S]`` bool -> masked categorical."""
        logits = self.net(obs)
        return Categorical(logits=logits.masked_fill(~available, -1e9))


class QPParameterActor(nn.Module):
    def __init__(self, obs_dim: int, phi_dim: int, hidden: int, raw_default: torch.Tensor, init_log_std: float):
        super().__init__()
        self.net = mlp(obs_dim, phi_dim, hidden, out_gain=0.01)
        with torch.no_grad():
            self.net[-1].bias.copy_(raw_default)
        self.log_std = nn.Parameter(torch.full((phi_dim,), float(init_log_std)))

    def dist(self, obs: torch.Tensor) -> Normal:
        mean = self.net(obs)
        return Normal(mean, self.log_std.exp().expand_as(mean))


class ValueNet(nn.Module):
    def __init__(self, inp: int, hidden: int):
        super().__init__()
        self.net = mlp(inp, 1, hidden)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x).squeeze(-1)
