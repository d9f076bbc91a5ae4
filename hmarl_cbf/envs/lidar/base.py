"""The LiDAR suite's common machinery (DGPPO's ``LidarEnv``, natively batched in torch).

Agents (discs of radius ``r``) move in a square arena among rotated rectangular obstacles,
see lidar rays and neighbours within a sensing radius, and get one shared reward per step.
Subclasses choose the dynamics (double integrator or bicycle) and the task (assigned goals
or coverage). Geometry, units and the DGPPO definitions are in ENVIRONMENTS.md §2.

State of the batch (all ``torch`` tensors):
    ``states [B, N, state_dim]``, ``goals [B, N, 2]``, obstacles ``centers [B, O, 2]``,
    ``sizes [B, O, 2]``, ``angles [B, O]``, lidar ``hits [B, N, K, 2]``, step ``t [B]``.
"""

from __future__ import annotations

from abc import abstractmethod
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from ...safety import SafetyInputs, SafetyLayer, nearest_neighbors
from ...safety.dynamics import ControlAffineDynamics
from ..base import BatchedMultiAgentEnv, EnvArgumentError, StepResult, build_config
from .geometry import lidar_scan, rectangle_distance


@dataclass
class LidarEnvConfig:
    """Arguments of every LiDAR env (defaults: DGPPO's code; lengths in m, time in s).

    Attributes:
        n_agents: number of agents (3 to 32 tested; any ``≥ 1`` works).
        n_obstacles: rectangular obstacles per env.
        area_size: side of the square arena.
        dt: integration step.
        max_steps: episode length (never done early).
        agent_radius: agent disc radius ``r``.
        comm_radius: sensing / lidar range; neighbours farther away are not observed.
        n_rays, top_k_rays: lidar rays, and how many nearest returns are kept.
        obstacle_size_range: range of obstacle width and height.
        velocity_limit: ``|v|`` bound (per component for the double integrator, speed for
            the bicycle); states are clipped to it.
        control_limit: ``|u|`` bound (per component).
        gain: control gain (DGPPO's 10: ``v̇ = 10 a``; bicycle ``θ̇ = 10 v u0``).
        goal_tolerance: distance under which the reward's "not at goal" penalty stops.
        lidar_mask_radius: lidar returns farther than this are masked in the observation.
        obs_neighbors: nearest neighbours in the observation (capped at ``n_agents − 1``).
        safety_neighbors: nearest neighbours given CBF rows in the safety layer (capped).
        start_min_distance: starts (and goals) are farther apart than this; obstacles are
            inflated by half of it when sampling (DGPPO: ``2.2 r``; ``0`` means that default).
        constraint_dropout: the paper's "random constraint dropout" ablation: each agent's
            wall and obstacle rows are left out of its QP with this probability, per agent and
            step (0: never).
    """

    n_agents: int = 8
    n_obstacles: int = 3
    area_size: float = 1.5
    dt: float = 0.03
    max_steps: int = 128
    agent_radius: float = 0.05
    comm_radius: float = 0.5
    n_rays: int = 32
    top_k_rays: int = 8
    obstacle_size_range: tuple[float, float] = (0.1, 0.3)
    velocity_limit: float = 0.5
    control_limit: float = 1.0
    gain: float = 10.0
    goal_tolerance: float = 0.01
    lidar_mask_radius: float = 0.4
    obs_neighbors: int = 6
    safety_neighbors: int = 4
    start_min_distance: float = 0.0
    constraint_dropout: float = 0.0

    def validate(self) -> None:
        checks = [
            (0.0 <= self.constraint_dropout < 1.0, "constraint_dropout must lie in [0, 1)"),
            (self.n_agents >= 1, "n_agents must be >= 1"),
            (self.n_obstacles >= 0, "n_obstacles must be >= 0"),
            (self.area_size > 0 and self.dt > 0 and self.max_steps >= 1, "area_size, dt, max_steps must be > 0"),
            (self.agent_radius > 0 and self.comm_radius > 0, "agent_radius and comm_radius must be > 0"),
            (1 <= self.top_k_rays <= self.n_rays, "need 1 <= top_k_rays <= n_rays"),
            (len(self.obstacle_size_range) == 2
             and 0 < self.obstacle_size_range[0] <= self.obstacle_size_range[1],
             "obstacle_size_range must be (lo, hi) with 0 < lo <= hi"),
            (self.velocity_limit > 0 and self.control_limit > 0 and self.gain > 0,
             "velocity_limit, control_limit and gain must be > 0"),
            (self.obs_neighbors >= 0 and self.safety_neighbors >= 0, "neighbour counts must be >= 0"),
        ]
        for ok, msg in checks:
            if not ok:
                raise EnvArgumentError(f"LiDAR env: {msg}")

    @property
    def min_separation(self) -> float:
        return self.start_min_distance or 2.2 * self.agent_radius


class LidarEnv(BatchedMultiAgentEnv):
    """Base class of the LiDAR envs; see the module docstring for the state layout."""

    cost_names = ("agent", "obstacle")
    boundary_families = ("obstacles", "arena_x", "arena_y")
    #: the goal part of the observation is ``goal_slots × 2`` relative positions
    goal_slots_all: bool = False

    def __init__(self, num_envs: int = 1, device="cpu", seed: int = 0, dtype=torch.float32, **kwargs):
        super().__init__(num_envs, device, dtype)
        self.cfg: LidarEnvConfig = build_config(LidarEnvConfig, kwargs, self.name)
        c = self.cfg
        self.n_agents, self.max_steps = c.n_agents, c.max_steps
        self.k_obs = min(c.obs_neighbors, c.n_agents - 1)
        self.k_safe = min(c.safety_neighbors, c.n_agents - 1)
        self.action_dim = 2
        n_goal_obs = c.n_agents if self.goal_slots_all else 1
        self.obs_dim = (self.state_dim + 2 * n_goal_obs + 5 * self.k_obs + 3 * c.top_k_rays)
        self.global_state_dim = c.n_agents * (self.state_dim + 2) + 6 * c.n_obstacles
        B, N, O = num_envs, c.n_agents, c.n_obstacles
        z = lambda *s: torch.zeros(*s, dtype=dtype, device=self.device)  # noqa: E731
        self.states, self.goals = z(B, N, self.state_dim), z(B, N, 2)
        self.centers, self.sizes, self.angles = z(B, O, 2), z(B, O, 2), z(B, O)
        self.hits, self.hit_dist = z(B, N, c.top_k_rays, 2), z(B, N, c.top_k_rays)
        self.t = torch.zeros(B, dtype=torch.long, device=self.device)
        self._cache: dict[str, object] = {}  # geometry of the current state, cleared on change
        self.seed(seed)
        self.reset()

    # ------------------------------------------------------------ subclass API
    state_dim: int

    @abstractmethod
    def dynamics(self) -> ControlAffineDynamics:
        """The control-affine model the safety layer uses (matches :meth:`integrate`)."""

    @abstractmethod
    def integrate(self, states: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """One Euler step of the dynamics, clipped to the state limits."""

    @abstractmethod
    def initial_states(self, positions: torch.Tensor) -> torch.Tensor:
        """Full initial states from start positions ``[B', N, 2]`` (velocity 0)."""

    @abstractmethod
    def velocity(self, states: torch.Tensor) -> torch.Tensor:
        """``[..., 2]`` world-frame velocity vectors."""

    @abstractmethod
    def goal_distance(self) -> torch.Tensor:
        """``[B, N]`` task distances ``d`` of the reward (per agent, or per goal for Spread)."""

    @abstractmethod
    def agent_goals(self) -> torch.Tensor:
        """``[B, N, 2]`` the goal each agent heads for (its own; Spread: the nearest goal)."""

    @abstractmethod
    def rest_direction(self) -> torch.Tensor:
        """``[B, N, 2]`` unit direction a skill uses for an agent at rest."""

    def make_skills(self, config=None):
        """The env's :class:`~hmarl_cbf.skills.SkillSet` (the four LiDAR skills)."""
        from ...skills import lidar_skills

        return lidar_skills(config, v_max=self.cfg.velocity_limit)

    @abstractmethod
    def make_safety_layer(self, **kwargs) -> SafetyLayer:
        """The env's safety layer: its dynamics, barrier set and velocity CLF."""

    def action_box(self) -> tuple[np.ndarray, np.ndarray]:
        """Every control within ``±control_limit``."""
        lim = np.full(self.action_dim, self.cfg.control_limit)
        return -lim, lim

    @abstractmethod
    def control_bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-agent control bounds ``[B, N, 2]`` that keep the next velocity within limits."""

    # ------------------------------------------------------------------ reset
    def reset(self, seed: int | None = None, env_mask: torch.Tensor | None = None) -> torch.Tensor:
        if seed is not None:
            self.seed(seed)
        idx = (torch.arange(self.num_envs, device=self.device) if env_mask is None
               else env_mask.to(self.device).nonzero().squeeze(-1))
        if idx.numel():
            self._reset_envs(idx)
            self._cache.clear()
        return self.observation()

    def _rand(self, *shape) -> torch.Tensor:
        return torch.rand(*shape, generator=self.generator, dtype=self.dtype, device=self.device)

    def _reset_envs(self, idx: torch.Tensor) -> None:
        c, n = self.cfg, idx.numel()
        O = c.n_obstacles
        lo, hi = c.obstacle_size_range
        centers = self._rand(n, O, 2) * c.area_size
        sizes = lo + (hi - lo) * self._rand(n, O, 2)
        angles = self._rand(n, O) * 2 * torch.pi
        starts = self._sample_positions(centers, sizes, angles)
        goals = self._sample_positions(centers, sizes, angles)
        self.centers[idx], self.sizes[idx], self.angles[idx] = centers, sizes, angles
        self.goals[idx] = goals
        self.states[idx] = self.initial_states(starts)
        self.t[idx] = 0
        hits, dist = lidar_scan(self.states[idx, :, :2], centers, sizes, angles, c.n_rays, c.comm_radius,
                                c.top_k_rays)
        self.hits[idx], self.hit_dist[idx] = hits, dist

    def _sample_positions(self, centers, sizes, angles, candidates: int = 32, max_rounds: int = 200):
        """Rejection sampling (DGPPO's ``get_node_goal_rng``): points in the arena farther than
        ``min_separation`` from each other and outside the obstacles inflated by half of it."""
        c = self.cfg
        n = centers.shape[0]
        sep = c.min_separation
        out = torch.zeros(n, c.n_agents, 2, dtype=self.dtype, device=self.device)
        for i in range(c.n_agents):
            pending = torch.arange(n, device=self.device)
            for _ in range(max_rounds):
                cand = self._rand(pending.numel(), candidates, 2) * c.area_size
                ok = torch.ones(cand.shape[:2], dtype=torch.bool, device=self.device)
                if i:
                    ok &= (torch.cdist(cand, out[pending, :i]) > sep).all(-1)
                if c.n_obstacles:
                    sdf, _ = rectangle_distance(cand, centers[pending], sizes[pending], angles[pending])
                    ok &= (sdf >= 0.5 * sep).all(-1)
                has = ok.any(1)
                first = ok.to(torch.int8).argmax(1)
                done = pending[has]
                out[done, i] = cand[has, first[has]]
                pending = pending[~has]
                if not pending.numel():
                    break
            else:
                raise EnvArgumentError(
                    f"{self.name}: could not place {c.n_agents} agents {sep:.3f} apart among "
                    f"{c.n_obstacles} obstacles in a {c.area_size} m arena; use fewer agents or "
                    "obstacles, or a larger area_size"
                )
        return out

    # ------------------------------------------------------------------- step
    def step(self, action: torch.Tensor) -> StepResult:
        c = self.cfg
        u = self.check_action(action).clamp(-c.control_limit, c.control_limit)
        reward = self.reward(u)
        cost = self.cost()
        self.states = self.integrate(self.states, u)
        self._cache.clear()
        self.t = self.t + 1
        self.hits, self.hit_dist = lidar_scan(self.states[..., :2], self.centers, self.sizes, self.angles,
                                              c.n_rays, c.comm_radius, c.top_k_rays)
        truncated = self.t >= self.max_steps
        done = torch.zeros_like(truncated)
        return StepResult(self.observation(), reward, cost, done, truncated)

    # ------------------------------------------------------ reward and cost
    def reward(self, u: torch.Tensor) -> torch.Tensor:
        """``[B]`` DGPPO's reward of the current (pre-step) state and the clipped action."""
        d = self.goal_distance()
        r = -0.01 * d.mean(-1) - 0.001 * (d > self.cfg.goal_tolerance).to(d.dtype).mean(-1)
        return r - 0.0001 * (u * u).sum(-1).mean(-1)

    def agent_rewards(self, u: torch.Tensor) -> torch.Tensor:
        """``[B, N]`` per-agent reward terms (for grouping): DGPPO's terms with ``d_i`` the
        distance to the agent's goal (Spread: its nearest goal). Their mean is :meth:`reward`
        for the Target envs (Spread's reward is per goal, so only approximately)."""
        d = (self.states[..., :2] - self.agent_goals()).norm(dim=-1)
        return -0.01 * d - 0.001 * (d > self.cfg.goal_tolerance).to(d.dtype) - 0.0001 * (u * u).sum(-1)

    def _cached(self, key, fn):
        if key not in self._cache:
            self._cache[key] = fn()
        return self._cache[key]

    def pairwise_distances(self) -> torch.Tensor:
        """``[B, N, N]`` agent–agent distances, ``inf`` on the diagonal."""
        def compute():
            p = self.states[..., :2]
            eye = torch.eye(self.n_agents, dtype=torch.bool, device=self.device)
            return torch.cdist(p, p).masked_fill(eye, torch.inf)
        return self._cached("pairwise", compute)

    def agent_distances(self) -> torch.Tensor:
        """``[B, N]`` distance to the nearest other agent (``inf`` for a single agent)."""
        return self.pairwise_distances().amin(-1)

    def cost(self) -> torch.Tensor:
        """``[B, N, 2]`` DGPPO's costs (unsafe iff ``≥ 0``): ``[2r − min_j ‖p_i − p_j‖,
        r − min_k ‖p_i − hit_k‖]`` from the lidar returns. (DGPPO additionally shifts by
        ±0.5 and clips to ``[−1, 1]`` for its critic; the sign, hence safety, is the same.)"""
        r = self.cfg.agent_radius
        agent = 2 * r - self.agent_distances().clamp(max=1e6)
        obstacle = r - self.hit_dist.amin(-1)
        return torch.stack([agent, obstacle], -1)

    def obstacle_distances(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Exact signed distances ``[B, N, O]`` to every obstacle and their normals ``[B, N, O, 2]``."""
        return self._cached("obstacles", lambda: rectangle_distance(self.states[..., :2], self.centers,
                                                                    self.sizes, self.angles))

    def exact_clearance(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Exact-geometry clearances ``[B, N]`` (safe iff ``≥ 0``): to the nearest agent
        (``min_j ‖p_i − p_j‖ − 2r``) and to the nearest obstacle (``min_k sdf − r``)."""
        r = self.cfg.agent_radius
        agent = self.agent_distances().clamp(max=1e6) - 2 * r
        if self.cfg.n_obstacles:
            sdf, _ = self.obstacle_distances()
            obstacle = sdf.amin(-1) - r
        else:
            obstacle = torch.full_like(agent, 1e6)
        return agent, obstacle

    def intrinsic_pre(self) -> torch.Tensor:
        """What :meth:`intrinsic_reward` needs from the pre-step state: the goal distances ``[B, N]``."""
        return (self.states[..., :2] - self.agent_goals()).norm(dim=-1)

    def intrinsic_reward(self, u: torch.Tensor, target: torch.Tensor, pre: torch.Tensor, rc) -> torch.Tensor:
        """``[B, N]`` low-level reward of the step just taken (see :class:`~hmarl_cbf.config.RewardConfig`)."""
        v_max, dt = self.cfg.velocity_limit, self.cfg.dt
        after = (self.states[..., :2] - self.agent_goals()).norm(dim=-1)
        v_err = (self.velocity(self.states) - target).pow(2).sum(-1) / v_max**2
        at_goal = (after <= 2 * self.cfg.agent_radius).to(u.dtype)
        return (-rc.c1 * u.pow(2).sum(-1) - rc.c2 * v_err + rc.c5 * (pre - after) / (v_max * dt)
                + rc.c6 * at_goal)

    def group_members(self, group_size: int) -> torch.Tensor:
        """``[B, N, N]`` grouping (:func:`~hmarl_cbf.rollout.collector.spatial_groups` around the arena centre)."""
        from ...rollout.collector import spatial_groups

        return spatial_groups(self.states[..., :2], self.cfg.area_size, group_size)

    def make_recorder(self):
        from ...metrics import EpisodeRecorder

        return EpisodeRecorder(self)

    def trajectory_frame(self) -> dict[str, torch.Tensor]:
        return {"positions": self.states[..., :2].clone(), "headings": self.headings(), "alive": self.alive}

    def trajectory_static(self) -> dict[str, Any]:
        return {"final_positions": self.states[..., :2].clone(), "goals": self.goals, "obstacle_centers": self.centers,
                "obstacle_sizes": self.sizes, "obstacle_angles": self.angles}

    def clearances(self) -> dict[str, torch.Tensor]:
        """:meth:`exact_clearance` by barrier family: ``{"agent": [B, N], "obstacle": [B, N]}``."""
        agent, obstacle = self.exact_clearance()
        return {"agent": agent, "obstacle": obstacle}

    def headings(self) -> torch.Tensor:
        """``[B, N]`` heading angles [rad]: of the velocity (0 at rest) unless the model has its own."""
        v = self.velocity(self.states)
        return torch.atan2(v[..., 1], v[..., 0])

    # ------------------------------------------------------- observations
    def neighbor_features(self, k: int):
        """The ``k`` nearest neighbours within ``comm_radius``: relative ``[pos, vel]``
        ``[B, N, k, 4]`` (zero where masked) and the mask ``[B, N, k]``."""
        feat = torch.cat([self.states[..., :2], self.velocity(self.states)], -1)
        if k == 0:
            return feat.new_zeros(*feat.shape[:2], 0, 4), feat.new_zeros(*feat.shape[:2], 0, dtype=torch.bool)
        others, mask = nearest_neighbors(feat, k, radius=self.cfg.comm_radius,
                                         distances=self.pairwise_distances())
        rel = (others - feat.unsqueeze(2)) * mask.unsqueeze(-1)
        return rel, mask

    def goal_features(self) -> torch.Tensor:
        """``[B, N, 2·slots]`` goal positions relative to the agent."""
        p = self.states[..., :2]
        if self.goal_slots_all:
            return (self.goals.unsqueeze(1) - p.unsqueeze(2)).flatten(2)
        return self.goals - p

    def observation(self) -> torch.Tensor:
        """Per agent: own state, relative goal(s), ``obs_neighbors`` × (relative position and
        velocity, mask), ``top_k_rays`` × (relative lidar hit, mask); masked entries are 0."""
        rel, mask = self.neighbor_features(self.k_obs)
        p = self.states[..., :2]
        hit_rel = self.hits - p.unsqueeze(2)
        hit_mask = self.hit_dist < self.cfg.lidar_mask_radius
        hit_rel = hit_rel * hit_mask.unsqueeze(-1)
        B, N = p.shape[:2]
        parts = [self.states, self.goal_features(), rel.flatten(2), mask.to(self.dtype),
                 hit_rel.flatten(2), hit_mask.to(self.dtype)]
        obs = torch.cat(parts, -1)
        assert obs.shape == (B, N, self.obs_dim)
        return obs

    def global_state(self) -> torch.Tensor:
        """All agent states and goals, and every obstacle ``[cx, cy, w, h, cos θ, sin θ]``."""
        obst = torch.cat([self.centers, self.sizes, torch.cos(self.angles)[..., None],
                          torch.sin(self.angles)[..., None]], -1)
        return torch.cat([self.states.flatten(1), self.goals.flatten(1), obst.flatten(1)], -1)

    # ------------------------------------------------------ safety features
    def safety_inputs(self, targets: dict[str, torch.Tensor] | None = None) -> SafetyInputs:
        """Features for :meth:`make_safety_layer`'s layer: the ``safety_neighbors`` nearest
        agents within ``comm_radius``, the supporting half-plane of every obstacle within
        ``comm_radius`` (exact geometry: ``b = sdf − margin``), the arena walls within
        ``comm_radius``, and velocity-keeping control bounds."""
        c = self.cfg
        others, mask = {}, {}
        if self.k_safe:
            others["agents"], mask["agents"] = nearest_neighbors(
                self.states, self.k_safe, radius=c.comm_radius, distances=self.pairwise_distances())
        if c.n_obstacles:
            sdf, normal = self.obstacle_distances()
            offset = (normal * self.states[..., :2].unsqueeze(2)).sum(-1) - sdf
            others["obstacles"] = torch.cat([normal, offset.unsqueeze(-1)], -1)
            mask["obstacles"] = sdf < c.comm_radius
        p, a = self.states[..., :2], c.area_size
        wall = torch.stack([a - p, p], -1) < c.comm_radius  # [B, N, axis, (upper, lower)]
        mask["arena_x"], mask["arena_y"] = wall[:, :, 0], wall[:, :, 1]
        lb, ub = self.control_bounds()
        inputs = SafetyInputs(self.states, others, mask, targets=dict(targets or {}), u_lb=lb, u_ub=ub)
        return self._with_dropout(inputs)
