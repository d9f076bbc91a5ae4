"""What both HMARL-CBF variants share: the low-level observation and the trainer's hooks.

An algorithm object holds its networks and optimisers and implements
``select_skills``, ``sample_qp_parameters`` (acting), ``make_batch`` (per-step rollout
tensors -> its training data) and ``update``; the trainer checkpoints ``state_dict()``,
``optimizers()`` and ``extra_state()`` (e.g. replay buffers).
"""

from __future__ import annotations

import torch
from torch import nn


class HierarchicalAgent(nn.Module):
    """Base of the HMARL-CBF agents.

    Args:
        n_skills: size of the skill set; t_max: the skills' timeout (for the elapsed feature).
    """

    #: state-dict prefixes of the networks that act (what evaluation loads)
    actor_prefixes: tuple[str, ...] = ()

    def __init__(self, n_skills: int, t_max: int):
        super().__init__()
        self.n_skills, self.t_max = n_skills, t_max

    def low_obs(self, obs: torch.Tensor, skills) -> torch.Tensor:
        """``[B, N, low_obs_dim]``: observation, one-hot skill, its CLF target, elapsed / t_max."""
        onehot = torch.nn.functional.one_hot(skills.skill, self.n_skills).to(obs.dtype)
        elapsed = (skills.elapsed.to(obs.dtype) / self.t_max).unsqueeze(-1)
        return torch.cat([obs, onehot, skills.target.to(obs.dtype), elapsed], -1)

    @staticmethod
    def group_mean_obs(obs: torch.Tensor, members: torch.Tensor) -> torch.Tensor:
        """``[..., R, obs_dim]``: the mean observation of each row's group (``members [..., R, N]``)."""
        m = members.to(obs.dtype)
        return (m @ obs) / m.sum(-1, keepdim=True).clamp(min=1.0)

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        """Optimisers by checkpoint key."""
        raise NotImplementedError

    def extra_state(self) -> dict:
        """Training state besides networks and optimisers, saved with checkpoints."""
        return {}

    def load_extra_state(self, state: dict) -> None:
        """Restore :meth:`extra_state`."""

    def set_progress(self, env_steps: int) -> None:
        """Env steps trained so far (for schedules)."""
