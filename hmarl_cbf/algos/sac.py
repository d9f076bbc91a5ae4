"""SAC objectives for the QP-parameter policy (losses only).

The policy is a Gaussian over the unconstrained parameters ``raw``; the safety layer uses
``φ = φ_min + (φ_max − φ_min) · sigmoid(raw)``. Entropy is that of the unit-scale parameters
``u = sigmoid(raw) ∈ (0, 1)^d`` (the squashing's Jacobian included, as tanh is in SAC), so
its maximum is 0 (uniform) and the target entropy is negative.
"""

from __future__ import annotations

import torch
from torch.distributions import Normal


def unit_log_prob(dist: Normal, raw: torch.Tensor) -> torch.Tensor:
    """``log p(u)`` of ``u = sigmoid(raw)``, ``raw ~ dist``: ``[..., d] -> [...]``."""
    log_jac = torch.nn.functional.logsigmoid(raw) + torch.nn.functional.logsigmoid(-raw)  # log du/draw
    return (dist.log_prob(raw) - log_jac).sum(-1)


def soft_target(reward, done, next_q1, next_q2, next_logp, alpha, gamma: float):
    """``y = r + γ (1 − done) (min(Q̄1, Q̄2) − α log π(a'|s'))``."""
    return reward + gamma * done.logical_not().to(reward.dtype) * (torch.minimum(next_q1, next_q2) - alpha * next_logp)


def actor_loss(q1, q2, logp, alpha):
    """``E[α log π(ã|s) − min(Q1, Q2)(s, ã)]`` for reparameterised ``ã``."""
    return (alpha * logp - torch.minimum(q1, q2)).mean()


def alpha_loss(log_alpha: torch.Tensor, logp: torch.Tensor, target_entropy: float) -> torch.Tensor:
    """Automatic entropy tuning: ``−log α · E[log π + H_target]``; its gradient raises α when
    the policy's entropy ``−E[log π]`` is below the target and lowers it when above."""
    return -(log_alpha * (logp.detach() + target_entropy)).mean()


@torch.no_grad()
def polyak(target: torch.nn.Module, online: torch.nn.Module, tau: float) -> None:
    """``θ̄ ← (1 − τ) θ̄ + τ θ``."""
    for pt, p in zip(target.parameters(), online.parameters(), strict=True):
        pt.lerp_(p, tau)
