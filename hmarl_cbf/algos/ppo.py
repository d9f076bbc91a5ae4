"""PPO's objectives and the critics' return normaliser (they take tensors, not envs or networks)."""

from __future__ import annotations

import torch
from torch import nn


def clipped_policy_loss(logp: torch.Tensor, old_logp: torch.Tensor, adv: torch.Tensor, clip: float):
    """``−E[min(ρ A, clip(ρ, 1 ± ε) A)]`` and the fraction of clipped ratios."""
    ratio = torch.exp(logp - old_logp)
    loss = -torch.minimum(ratio * adv, ratio.clamp(1 - clip, 1 + clip) * adv).mean()
    return loss, ((ratio - 1).abs() > clip).float().mean()


def value_loss(v: torch.Tensor, ret: torch.Tensor) -> torch.Tensor:
    return 0.5 * (v - ret).pow(2).mean()


def normalize(adv: torch.Tensor) -> torch.Tensor:
    return (adv - adv.mean()) / (adv.std() + 1e-8) if adv.numel() > 1 else adv


class ReturnNormalizer(nn.Module):
    """Running mean and variance of a critic's return targets, so the critic learns ``(G − μ) / σ``
    whatever the reward's scale (MAPPO's value normalisation). The moments are exact over every
    target seen (Chan's parallel merge), kept as buffers, so they are checkpointed and a resumed
    run continues them. ``enabled = False`` makes both maps the identity.
    """

    def __init__(self, enabled: bool = True):
        super().__init__()
        self.enabled = enabled
        self.register_buffer("mean", torch.zeros((), dtype=torch.float64))
        self.register_buffer("var", torch.ones((), dtype=torch.float64))
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))

    @torch.no_grad()
    def update(self, targets: torch.Tensor) -> None:
        """Merge a batch of targets (any shape) into the moments."""
        if not self.enabled or targets.numel() == 0:
            return
        x = targets.detach().to(torch.float64).flatten()
        n, m, v = float(x.numel()), x.mean(), x.var(unbiased=False)
        total = self.count + n
        delta = m - self.mean
        self.var.copy_((self.count * self.var + n * v + delta.pow(2) * self.count * n / total) / total)
        self.mean.add_(delta * n / total)
        self.count.copy_(total)

    def _std(self) -> torch.Tensor:
        return self.var.clamp(min=1e-8).sqrt()

    def normalize(self, ret: torch.Tensor) -> torch.Tensor:
        """Targets in the critic's units."""
        return ((ret - self.mean) / self._std()).to(ret.dtype) if self.enabled else ret

    def denormalize(self, v: torch.Tensor) -> torch.Tensor:
        """Critic outputs in return units."""
        return (v * self._std() + self.mean).to(v.dtype) if self.enabled else v
