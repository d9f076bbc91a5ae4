"""Policies that drive a rollout: choose skills and the QP parameters that execute them.

A policy has two methods, batched over ``[B, N]`` agents:
``select_skills(obs, available) -> skill [B, N]`` (called for agents whose skill ended) and
``qp_parameters(obs, skills) -> φ [B, N, dim]`` (every step; ``skills`` is the env's
:class:`~hmarl_cbf.skills.SkillSet` with every agent's running skill, target and elapsed
steps). The learned HMARL-CBF policy implements the same two methods.
"""

from __future__ import annotations

import torch


class UniformSkillPolicy:
    """Skills uniformly at random among the available ones; default QP parameters.

    Args:
        phi_default: ``[dim]`` QP parameters (the safety layer's ``spec.default()``).
        generator: random generator (seeded by the caller for reproducibility).
    """

    name = "uniform"

    def __init__(self, phi_default: torch.Tensor, generator: torch.Generator):
        self.phi_default, self.generator = phi_default, generator

    def select_skills(self, obs: torch.Tensor, available: torch.Tensor) -> torch.Tensor:
        B, N, S = available.shape
        weights = available.reshape(B * N, S).to(torch.float32)
        return torch.multinomial(weights, 1, generator=self.generator).reshape(B, N)

    def qp_parameters(self, obs: torch.Tensor, skills) -> torch.Tensor:
        return self.phi_default.to(obs).expand(*obs.shape[:2], -1)


class LearnedSkillPolicy:
    """A trained :class:`~hmarl_cbf.algos.HMARLCBF` agent, acting greedily (most likely skill,
    mean QP parameters) or by sampling."""

    name = "learned"

    def __init__(self, agent, deterministic: bool = True, generator: torch.Generator | None = None):
        self.agent, self.deterministic, self.generator = agent, deterministic, generator

    def select_skills(self, obs, available):
        return self.agent.select_skills(obs, available, self.deterministic, self.generator)[0]

    def qp_parameters(self, obs, skills):
        low = self.agent.low_obs(obs, skills)
        return self.agent.sample_qp_parameters(low, self.deterministic, self.generator)[0]


POLICIES = {"uniform": UniformSkillPolicy}
