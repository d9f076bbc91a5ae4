"""PPO objectives (losses only: they take tensors, not envs or networks)."""

from __future__ import annotations

import torch


def clipped_policy_loss(logp: torch.Tensor, old_logp: torch.Tensor, adv: torch.Tensor, clip: float):
    """``−E[min(ρ A, clip(ρ, 1 ± ε) A)]`` and the fraction of clipped ratios."""
    ratio = torch.exp(logp - old_logp)
    loss = -torch.minimum(ratio * adv, ratio.clamp(1 - clip, 1 + clip) * adv).mean()
    return loss, ((ratio - 1).abs() > clip).float().mean()


def value_loss(v: torch.Tensor, ret: torch.Tensor) -> torch.Tensor:
    return 0.5 * (v - ret).pow(2).mean()


def normalize(adv: torch.Tensor) -> torch.Tensor:
    return (adv - adv.mean()) / (adv.std() + 1e-8) if adv.numel() > 1 else adv
