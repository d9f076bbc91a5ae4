"""What both HMARL-CBF variants share: the low-level observation and the trainer's hooks.

An algorithm object holds its networks and optimisers and implements
``select_skills``, ``sample_qp_parameters`` (acting), ``act_low`` (one exploring low-level
step through the safety layer), ``make_batch`` (per-step rollout tensors -> its training data)
and ``update``; the trainer binds the run's safety layer (:meth:`HierarchicalAgent.bind_safety_layer`)
and checkpoints ``state_dict()``, ``optimizers()`` and ``extra_state()`` (e.g. replay buffers).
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
    #: how the low level learns (config ``low_level_gradient``): ``score`` or ``through_qp``
    low_level_gradient: str = "score"

    def __init__(self, n_skills: int, t_max: int):
        super().__init__()
        self.n_skills, self.t_max = n_skills, t_max
        object.__setattr__(self, "safety_layer", None)  # not a submodule: no state, not checkpointed

    def bind_safety_layer(self, layer) -> None:
        """The run's :class:`~hmarl_cbf.safety.SafetyLayer` (the update of ``through_qp`` solves its QP)."""
        object.__setattr__(self, "safety_layer", layer)

    @property
    def stores_qp_inputs(self) -> bool:
        """Whether the collector keeps each step's :class:`~hmarl_cbf.safety.SafetyInputs` (``qp_inputs``)."""
        return self.low_level_gradient == "through_qp"

    def act_low(self, low_obs: torch.Tensor, inputs, layer, generator: torch.Generator | None = None):
        """One exploring low-level step: ``(u [B, N, nu], SafetyInfo, action, log π [B, N])``.
        ``score``: the action is the sampled unconstrained QP parameters ``raw``, ``u`` the QP's
        solution for ``φ = spec.squash(raw)``."""
        phi, raw, logp = self.sample_qp_parameters(low_obs, generator=generator)
        u, info = layer(inputs, phi)
        return u, info, raw, logp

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
