"""The four LiDAR-suite skills (paper appendix "Skills Description"), tracked by the velocity CLF.

With ``v₀`` the velocity vector at initiation, ``s₀ = ‖v₀‖`` and ``θ₀`` its direction (at
rest: the direction to the agent's goal for the double integrator, the heading for the
bicycle), the targets ``v_des`` are:

- speed up:   ``min(s₀ + Δv, v_max) [cos θ₀, sin θ₀]``
- slow down:  ``max(s₀ − Δv, 0) [cos θ₀, sin θ₀]`` — at rest this is *hold still* (``v_des = 0``,
  always available, ends after one step), the only way to stay at a reached goal: every
  other skill moves the agent at least at ``v_turn`` or ``Δv``
- turn left:  ``max(s₀, v_turn) [cos(θ₀ + Δθ), sin(θ₀ + Δθ)]``
- turn right: ``max(s₀, v_turn) [cos(θ₀ − Δθ), sin(θ₀ − Δθ)]``

A skill ends when ``‖v − v_des‖ ≤ tolerance`` or after ``t_max`` steps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .base import Skill, SkillSet


@dataclass
class LidarSkillConfig:
    """Skill parameters (speeds in m/s, angles in rad, durations in env steps).

    Attributes:
        delta_v: speed change of speed up / slow down.
        delta_theta: heading change of the turns.
        turn_speed: minimum speed of a turn (so that turning from rest moves the agent).
        tolerance: the target is reached when ``‖v − v_des‖`` is at most this.
        t_max: timeout of every skill.
    """

    delta_v: float = 0.2
    delta_theta: float = math.pi / 4
    turn_speed: float = 0.2
    tolerance: float = 0.05
    t_max: int = 16


def _reference(env):
    """Speed ``s₀ [B, N]`` and unit direction ``[B, N, 2]`` of the current motion."""
    v = env.velocity(env.states)
    speed = v.norm(dim=-1)
    rest = env.rest_direction()
    moving = (speed > 1e-3).unsqueeze(-1)
    direction = torch.where(moving, v / speed.clamp(min=1e-6).unsqueeze(-1), rest)
    return speed, direction


def _rotate(d: torch.Tensor, angle: float) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    return torch.stack([c * d[..., 0] - s * d[..., 1], s * d[..., 0] + c * d[..., 1]], -1)


def lidar_skills(config: LidarSkillConfig | None = None, v_max: float = 0.5) -> SkillSet:
    """The skill set of every LiDAR env (its CLF is the safety layer's ``velocity``)."""
    c = config or LidarSkillConfig()

    def speed_up(env):
        s, d = _reference(env)
        return (s + c.delta_v).clamp(max=v_max).unsqueeze(-1) * d

    def slow_down(env):
        s, d = _reference(env)
        return (s - c.delta_v).clamp(min=0.0).unsqueeze(-1) * d

    def turn(sign):
        def target(env):
            s, d = _reference(env)
            return s.clamp(min=c.turn_speed).unsqueeze(-1) * _rotate(d, sign * c.delta_theta)
        return target

    def reached(env, target):
        return (env.velocity(env.states) - target).norm(dim=-1) <= c.tolerance

    def can_speed_up(env):
        return _reference(env)[0] < v_max - 0.5 * c.tolerance

    always = lambda env: torch.ones(env.states.shape[:2], dtype=torch.bool, device=env.states.device)  # noqa: E731
    skills = [
        Skill("speed_up", can_speed_up, speed_up, reached),
        Skill("slow_down", always, slow_down, reached),
        Skill("turn_left", always, turn(+1.0), reached),
        Skill("turn_right", always, turn(-1.0), reached),
    ]
    return SkillSet(skills, "velocity", c.t_max)
