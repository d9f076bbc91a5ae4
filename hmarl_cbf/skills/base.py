"""Skills: data plus three functions (availability, target at initiation, termination).

A :class:`SkillSet` is the list of an env's skills (its length is the high-level action
space) and the batched bookkeeping of which skill every agent runs: ``skill [B, N]``,
``elapsed [B, N]`` steps and the skill's CLF ``target [B, N, target_dim]``, fixed when the
skill starts (paper: the termination set depends on the initiation state).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class Skill:
    """One skill.

    Attributes:
        name: e.g. ``"speed_up"``.
        available: ``env -> [B, N]`` bool, may the skill start now (initiation set).
        target: ``env -> [B, N, target_dim]``, the CLF target fixed at initiation.
        reached: ``(env, target) -> [B, N]`` bool, the termination set is reached.
    """

    name: str
    available: Callable
    target: Callable
    reached: Callable


class SkillSet:
    """The skills of an env and every agent's running skill.

    Args:
        skills: the skills (index = high-level action).
        clf_name: the safety layer CLF whose target the skills set.
        t_max: a skill ends after at most this many env steps (timeout).
    """

    def __init__(self, skills: list[Skill], clf_name: str, t_max: int):
        if not skills:
            raise ValueError("a skill set needs at least one skill")
        if t_max < 1:
            raise ValueError(f"t_max must be >= 1, got {t_max}")
        self.skills, self.clf_name, self.t_max = list(skills), clf_name, t_max
        self.skill: torch.Tensor | None = None
        self.elapsed: torch.Tensor | None = None
        self.target: torch.Tensor | None = None

    @property
    def names(self) -> list[str]:
        return [s.name for s in self.skills]

    def __len__(self) -> int:
        return len(self.skills)

    def availability(self, env) -> torch.Tensor:
        """``[B, N, S]`` bool; at least one skill is always available."""
        avail = torch.stack([s.available(env) for s in self.skills], -1)
        none = ~avail.any(-1, keepdim=True)
        return avail | none  # an agent with nothing available may run anything

    def start(self, env, skill: torch.Tensor, mask: torch.Tensor | None = None) -> None:
        """Start ``skill [B, N]`` (long) for the agents where ``mask [B, N]`` (default: all)."""
        B, N = skill.shape
        if mask is None:
            mask = torch.ones(B, N, dtype=torch.bool, device=skill.device)
        if skill.min() < 0 or skill.max() >= len(self.skills):
            raise ValueError(f"skill indices must lie in [0, {len(self.skills) - 1}]")
        fresh = self.skill is None or self.skill.shape != (B, N)
        if not fresh and not bool(mask.any()):
            return
        # only the targets of the skills that start (usually one or two of them)
        chosen = range(len(self.skills)) if fresh else torch.unique(skill[mask]).tolist()
        new = None
        for k in chosen:
            target = self.skills[k].target(env)
            new = target if new is None else torch.where((skill == k).unsqueeze(-1), target, new)
        if fresh:
            self.skill = torch.zeros(B, N, dtype=torch.long, device=skill.device)
            self.elapsed = torch.zeros(B, N, dtype=torch.long, device=skill.device)
            self.target = torch.zeros_like(new)
        self.skill = torch.where(mask, skill, self.skill)
        self.elapsed = torch.where(mask, torch.zeros_like(self.elapsed), self.elapsed)
        self.target = torch.where(mask.unsqueeze(-1), new, self.target)

    def clf_targets(self) -> dict[str, torch.Tensor]:
        """The running skills' targets, keyed by CLF name (for :class:`SafetyInputs`)."""
        return {self.clf_name: self.target}

    def advance(self, env) -> torch.Tensor:
        """After an env step: count it and return ``[B, N]`` bool, which skills ended
        (termination set reached, or ``t_max`` steps elapsed)."""
        self.elapsed = self.elapsed + 1
        reached = torch.zeros_like(self.skill, dtype=torch.bool)
        for k, s in enumerate(self.skills):
            on = self.skill == k
            if on.any():
                reached |= on & s.reached(env, self.target)
        return reached | (self.elapsed >= self.t_max)
