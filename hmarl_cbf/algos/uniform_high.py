"""The paper's "uniform high level" ablation: HMARL-CBF's low level trained while every agent's
skill is drawn uniformly among its available skills (no skill policy is learned).

Everything else is HMARL-CBF on-policy (:class:`~.hmarl_cbf.HMARLCBF`): the same collection,
the same low-level PPO on the revised reward ``λ A_H / N + (1 − λ) r_L``, whose ``A_H`` comes
from the high-level critic, still trained (it values the uniform skill choice). Evaluation
keeps drawing skills uniformly (there is no most likely skill), from the evaluation's seeded
generator; the low level acts greedily.
"""

from __future__ import annotations

import torch

from .hmarl_cbf import HMARLCBF


class UniformHighHMARLCBF(HMARLCBF):
    """:class:`~.hmarl_cbf.HMARLCBF` with a uniform high level (same constructor)."""

    name = "uniform-high"
    actor_prefixes = ("qp_actor.",)
    learns_skills = False

    def select_skills(self, obs, available, deterministic: bool = False, generator=None):
        """``(skill [B, N], log π [B, N])``: uniform over ``available [B, N, S]`` whatever
        ``deterministic``; ``log π = −log(number available)``."""
        weights = available.to(torch.float32)
        count = weights.sum(-1)
        flat = weights.reshape(-1, weights.shape[-1])
        z = torch.multinomial(flat, 1, generator=generator).reshape(count.shape)
        return z, -torch.log(count)
