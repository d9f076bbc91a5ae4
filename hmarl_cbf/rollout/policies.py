"""Policies that drive a rollout: choose skills and the QP parameters that execute them.

A policy has two methods, batched over ``[B, N]`` agents:
``select_skills(obs, available) -> skill [B, N]`` (called for agents whose skill ended) and
``qp_parameters(obs, skills) -> φ [B, N, dim]`` (every step; ``skills`` is the env's
:class:`~hmarl_cbf.skills.SkillSet` with every agent's running skill, target and elapsed
steps). The learned HMARL-CBF policy implements the same two methods.

A policy that reads what each vehicle observes beyond ``obs`` (its features and navigation
state) also has ``bind(env)``, called once the env exists; a policy with ``env_args`` asks
the env for those arguments (``metadrive-idm``: MetaDrive's IDM drives).
"""

from __future__ import annotations

import numpy as np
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
    mean QP parameters) or by sampling. Without a generator of its own it draws (when it draws:
    sampling, or the uniform-high ablation's skills) from the rollout's seeded one
    (:meth:`use_generator`)."""

    name = "learned"

    def __init__(self, agent, deterministic: bool = True, generator: torch.Generator | None = None):
        self.agent, self.deterministic, self.generator = agent, deterministic, generator
        self._own_generator = generator is not None

    def use_generator(self, generator: torch.Generator) -> None:
        """The rollout's generator for this batch of episodes (ignored with a generator of its own)."""
        if not self._own_generator:
            self.generator = generator

    def select_skills(self, obs, available):
        return self.agent.select_skills(obs, available, self.deterministic, self.generator)[0]

    def qp_parameters(self, obs, skills):
        low = self.agent.low_obs(obs, skills)
        return self.agent.sample_qp_parameters(low, self.deterministic, self.generator)[0]


class RuleBasedDrivingPolicy(UniformSkillPolicy):
    """A rule-based high level over the five driving skills (default QP parameters):

    - **yield** when the vehicle ahead in the ego's lane is within ``gap_time · v + gap_min``
      (bumper to bumper) or would be reached within ``ttc`` seconds, or when a vehicle that
      crosses the ego's path inside a junction is closer than ``conflict_gap``;
    - **left / right lane change** out of a lane whose path ends within ``lane_end_distance``
      m (towards the lane beside it that goes on: out of the merging scenario's acceleration
      lane, out of a lane that leads into a tollgate booth, out of the intersection's inner
      lane before a U-turn), when the gap in that lane is at least ``gap_min`` ahead and
      behind, plus what the vehicles there close in within ``change_time`` seconds, or once
      the change is under way (half a metre towards it);
    - **accelerate** below the cruise speed ``min(v_cruise, route speed limit)``;
    - **cruise** otherwise.

    It reads each vehicle's own features (the env's ``others``, lanes, route speed limit and
    lane end: :meth:`bind`), the same a ``features`` observation holds. A diagnostic of what
    the low level can do, and a baseline the learned high level must beat.
    """

    name = "rules"
    suites = ("metadrive",)
    CRUISE, ACCELERATE, YIELD, LEFT, RIGHT = range(5)

    def __init__(self, phi_default, generator, v_cruise: float = 10.0, gap_time: float = 1.0,
                 gap_min: float = 4.0, ttc: float = 3.0, conflict_gap: float = 12.0,
                 lane_end_distance: float = 60.0, change_time: float = 3.0):
        super().__init__(phi_default, generator)
        self.v_cruise, self.gap_time, self.gap_min, self.ttc = v_cruise, gap_time, gap_min, ttc
        self.conflict_gap, self.lane_end_distance, self.change_time = conflict_gap, lane_end_distance, change_time
        self.env = None

    def bind(self, env) -> None:
        if getattr(env, "dynamics_name", "") != "frenet_bicycle":
            raise ValueError(f"policy 'rules' drives the MetaDrive suite, not {env.name}")
        self.env = env

    def select_skills(self, obs, available):
        a = self.env._np
        x, y, mask = a["x"], a["others"], a["others_mask"]
        p, d, psi, v = x[..., 0], x[..., 1], x[..., 2], x[..., 3]
        width = np.maximum(a["lane"][..., 2], 1.0)
        dp, dd = y[..., 0] - p[..., None], y[..., 1] - d[..., None]
        gap = dp - y[..., 4]
        p_dot = (v * np.cos(psi))[..., None]
        same_lane = mask & (dp > 0) & (np.abs(dd) < y[..., 5] + 0.3)
        closing = np.maximum(p_dot - y[..., 2], 1e-3)
        near = same_lane & ((gap < self.gap_time * v[..., None] + self.gap_min) | (gap / closing < self.ttc))
        junction = ~a["marked"].any(-1)
        crossing = mask & (dp > 0) & (gap < self.conflict_gap) & (np.abs(y[..., 3]) > 1.0) & junction[..., None]
        must_yield = (near | crossing).any(-1)
        limit = np.minimum(a["speed_limit"], self.v_cruise)
        skill = np.where(v < limit - 1.0, self.ACCELERATE, self.CRUISE)
        # out of a lane whose path ends, towards the side that goes on (index 0 is the leftmost lane)
        side = a["lane_escape"]
        ending = (a["lane_end"] < self.lane_end_distance) & (side != 0)
        toward = -side[..., None] * dd  # lateral offset towards the escape side (d is left-positive)
        # the gap in the lane it changes to: room ahead of and behind it, at least gap_min, and
        # more by what the others close in during the change (change_time)
        target = mask & (toward > 0.5 * width[..., None]) & (toward < 1.5 * width[..., None])
        closing_in = np.where(dp >= 0, p_dot - y[..., 2], y[..., 2] - p_dot)
        room = np.abs(dp) - y[..., 4]
        taken = (target & (room < self.gap_min + np.maximum(closing_in, 0.0) * self.change_time)).any(-1)
        # a change under way goes on whatever is beside (the barriers keep it apart): stopped
        # half-way at the lane's end it could never finish
        under_way = -side * d > 0.5
        skill = np.where(ending & (~taken | under_way), np.where(side < 0, self.LEFT, self.RIGHT), skill)
        skill = np.where(must_yield, self.YIELD, skill)
        skill = torch.from_numpy(skill).to(available.device)
        ok = available.gather(-1, skill.unsqueeze(-1)).squeeze(-1)
        fallback = torch.where(available[..., self.ACCELERATE], self.ACCELERATE, self.CRUISE)
        return torch.where(ok, skill, fallback)


class MetaDriveIDMPolicy(UniformSkillPolicy):
    """MetaDrive's own ``IDMPolicy`` drives every vehicle (``agent_policy=IDMPolicy``): no
    skills and no CBF act (the layer's controls are computed, so its diagnostics are
    measured, and ignored). The rule-based reference of MetaDrive, reported with our metrics."""

    name = "metadrive-idm"
    suites = ("metadrive",)
    env_args = {"driver": "idm"}

    def bind(self, env) -> None:
        """Nothing to read: MetaDrive's IDM sees the simulator itself."""


POLICIES = {"uniform": UniformSkillPolicy, "rules": RuleBasedDrivingPolicy, "metadrive-idm": MetaDriveIDMPolicy}
