"""Networks of HMARL-CBF (shared by all agents; batch dims ``[..., features]``).

- :class:`SkillActor` — ``π_H(z | o)``: masked categorical over the env's skills.
- :class:`QPParameterActor` — ``Γ_ν(o, z)``: a diagonal Gaussian over the unconstrained QP
  parameters; ``φ = spec.squash(raw)`` maps a sample into ``(0, φ_max]``. Its mean starts at
  the safety layer's default parameters.
- :class:`ValueNet` — critics: the centralised high-level critic takes the global state and
  the agent's own observation (agent-specific global state, as in MAPPO); the low-level critic
  takes the low-level observation.

Off-policy variant (QMIX + SAC):

- :class:`SkillQNet` — per-agent skill utilities ``Q_i(o, ·)`` (shared weights).
- :class:`MonotonicMixer` — QMIX's ``Q_tot = f(Q_1..Q_N; s)`` with non-negative weights from
  hypernetworks on the (group) state, so ``∂Q_tot/∂Q_i ≥ 0``.
- :class:`SquashedGaussianQPActor` — SAC's state-dependent Gaussian over the unconstrained
  QP parameters (mean starts at the defaults).
- :class:`TwinQ` — SAC's two critics ``Q(o_L, u)`` on the low-level observation and the
  parameters in unit scale ``u = sigmoid(raw) ∈ (0, 1)``.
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


def gaussian_sample(dist: Normal, generator: torch.Generator | None = None) -> torch.Tensor:
    """Reparameterised sample ``mean + std · ε`` of a diagonal Gaussian, ``ε`` from ``generator``
    (so rollouts and updates are reproducible from their own generators)."""
    return dist.mean + dist.stddev * torch.randn(dist.mean.shape, generator=generator, device=dist.mean.device)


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


class SkillQNet(nn.Module):
    def __init__(self, obs_dim: int, n_skills: int, hidden: int):
        super().__init__()
        self.net = mlp(obs_dim, n_skills, hidden)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """``obs [..., obs_dim]`` -> utilities ``[..., S]``."""
        return self.net(obs)


class MonotonicMixer(nn.Module):
    """``Q_tot = w2(s)ᵀ elu(W1(s)ᵀ q + b1(s)) + b2(s)`` with ``W1, w2 ≥ 0`` (absolute values).

    Args:
        n_agents: length of ``q`` (agent slots; absent agents enter as 0).
        state_dim: size of the conditioning state.
        embed: mixing width.
    """

    def __init__(self, n_agents: int, state_dim: int, embed: int):
        super().__init__()
        self.n_agents, self.embed = n_agents, embed
        self.w1 = nn.Sequential(nn.Linear(state_dim, embed), nn.ReLU(), nn.Linear(embed, n_agents * embed))
        self.b1 = nn.Linear(state_dim, embed)
        self.w2 = nn.Sequential(nn.Linear(state_dim, embed), nn.ReLU(), nn.Linear(embed, embed))
        self.b2 = nn.Sequential(nn.Linear(state_dim, embed), nn.ReLU(), nn.Linear(embed, 1))

    def forward(self, q: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """``q [..., N]``, ``state [..., state_dim]`` -> ``Q_tot [...]``."""
        w1 = self.w1(state).abs().reshape(*state.shape[:-1], self.n_agents, self.embed)
        hidden = torch.nn.functional.elu((q.unsqueeze(-2) @ w1).squeeze(-2) + self.b1(state))
        return (hidden * self.w2(state).abs()).sum(-1) + self.b2(state).squeeze(-1)


class SquashedGaussianQPActor(nn.Module):
    LOG_STD_MIN, LOG_STD_MAX = -5.0, 1.0

    def __init__(self, obs_dim: int, phi_dim: int, hidden: int, raw_default: torch.Tensor, init_log_std: float):
        super().__init__()
        self.net = mlp(obs_dim, 2 * phi_dim, hidden, out_gain=0.01)
        with torch.no_grad():
            self.net[-1].bias[:phi_dim].copy_(raw_default)
            self.net[-1].bias[phi_dim:].fill_(init_log_std)
        self.phi_dim = phi_dim

    def dist(self, obs: torch.Tensor) -> Normal:
        """Gaussian over ``raw`` (the squashing is the caller's, see ``unit_log_prob``)."""
        mean, log_std = self.net(obs).split(self.phi_dim, -1)
        return Normal(mean, log_std.clamp(self.LOG_STD_MIN, self.LOG_STD_MAX).exp())


class TwinQ(nn.Module):
    def __init__(self, obs_dim: int, phi_dim: int, hidden: int):
        super().__init__()
        self.q1, self.q2 = mlp(obs_dim + phi_dim, 1, hidden), mlp(obs_dim + phi_dim, 1, hidden)

    def forward(self, obs: torch.Tensor, unit_phi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``obs [..., obs_dim]``, ``unit_phi [..., phi_dim]`` -> two ``[...]`` values."""
        x = torch.cat([obs, unit_phi], -1)
        return self.q1(x).squeeze(-1), self.q2(x).squeeze(-1)
