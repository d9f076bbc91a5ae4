"""Evaluation rollouts: whole episodes of a batched env through skills and the safety layer.

:func:`run_episodes` runs ``episodes`` episodes (in parallel batches), every step:
skills end / start (the policy picks new ones), the policy gives QP parameters, the safety
layer turns them into certified controls, the env steps; every metric of METRICS.md is
accumulated from the env's own state and the layer's flags. Optionally the trajectories
are kept for plots, videos and ``.npz`` export.
"""

from __future__ import annotations

import math
import platform
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from ..envs import make_env
from ..metrics import EpisodeRecorder
from .policies import POLICIES


@dataclass
class RolloutResult:
    """Metrics (mean over episodes at the top level), their std, per-episode values, and
    optionally the trajectories (numpy arrays, see :func:`run_episodes`)."""

    metrics: dict[str, float]
    std: dict[str, float]
    per_episode: dict[str, list[float]]
    config: dict[str, Any]
    trajectories: dict[str, np.ndarray] | None = None
    info: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        """A strict-JSON dict (a non-finite number, which would be invalid JSON, becomes ``None``)."""
        clean = lambda v: v if math.isfinite(v) else None  # noqa: E731
        out: dict[str, Any] = {k: clean(v) for k, v in self.metrics.items()}
        out["std"] = {k: clean(v) for k, v in self.std.items()}
        out["per_episode"] = {k: [clean(x) for x in v] for k, v in self.per_episode.items()}
        out["config"] = self.config
        out.update(self.info)
        return out


def run_episodes(
    env_name: str,
    policy: str = "uniform",
    episodes: int = 10,
    seed: int = 0,
    env_args: dict[str, Any] | None = None,
    batch: int = 256,
    keep_trajectories: bool = False,
    device: str = "cpu",
    policy_obj=None,
) -> RolloutResult:
    """Run ``episodes`` episodes of ``env_name`` and measure them.

    Args:
        env_name: a registered LiDAR env.
        policy: ``"uniform"`` (random skills, default QP parameters), ignored when
            ``policy_obj`` (an object with ``select_skills`` / ``qp_parameters``) is given.
        seed: seeds the env (batch ``k`` is reset with ``seed + k``) and the policy.
        env_args: env arguments (validated by the env).
        batch: episodes run in parallel.
        keep_trajectories: also return ``positions [E, T, N, 2]``, ``headings [E, T, N]``,
            ``alive``, ``skills``, ``qp_feasible [E, T, N]`` (pre-step states ``s_0..s_{T−1}``),
            ``final_positions [E, N, 2]``, ``goals [E, N, 2]``, ``obstacle_centers / _sizes /
            _angles`` and ``agent_radius``.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if policy_obj is None and policy not in POLICIES:
        raise ValueError(f"unknown policy {policy!r}; available: {', '.join(POLICIES)}")
    env_args = dict(env_args or {})
    per_episode: dict[str, list[float]] = {}
    traj: dict[str, list[np.ndarray]] = {}
    solve_ms, wall, env_steps = [], 0.0, 0
    n_batches = math.ceil(episodes / batch)
    for k in range(n_batches):
        B = min(batch, episodes - k * batch)
        env = make_env(env_name, num_envs=B, device=device, seed=seed + k, **env_args)
        obs = env.reset(seed=seed + k)
        skills, layer = env.make_skills(), env.make_safety_layer()
        gen = torch.Generator(device=env.device).manual_seed(seed * 1_000_003 + k)
        pol = policy_obj or POLICIES[policy](layer.spec.default(env.dtype).to(env.device), gen)
        N, T = env.n_agents, env.max_steps
        recorder = EpisodeRecorder(env)
        steps: dict[str, list[torch.Tensor]] = {k: [] for k in ("positions", "headings", "alive", "skills",
                                                              "qp_feasible")}
        ended = torch.ones(B, N, dtype=torch.bool, device=env.device)
        start = time.perf_counter()
        with torch.no_grad():
            for _ in range(T):
                avail = skills.availability(env)
                skills.start(env, pol.select_skills(obs, avail), ended)
                phi = pol.qp_parameters(obs, skills)
                u, info = layer(env.safety_inputs(skills.clf_targets()), phi)
                if keep_trajectories:
                    steps["positions"].append(env.states[..., :2].clone())
                    steps["headings"].append(env.headings())
                    steps["alive"].append(env.alive)
                    steps["skills"].append(skills.skill.clone())
                    steps["qp_feasible"].append(~info.infeasible)
                res = env.step(u)
                obs = res.obs
                recorder.record_step(res, info)
                ended = skills.advance(env)
        wall += time.perf_counter() - start
        env_steps += B * T
        solve_ms.append(recorder.diag.mean_solve_ms())
        for name, v in recorder.per_env().items():
            per_episode.setdefault(name, []).extend(v.double().cpu().tolist())
        if keep_trajectories:
            for name, seq in steps.items():
                traj.setdefault(name, []).append(torch.stack(seq, 1).cpu().numpy())
            for name, t in (("final_positions", env.states[..., :2]), ("goals", env.goals),
                            ("obstacle_centers", env.centers), ("obstacle_sizes", env.sizes),
                            ("obstacle_angles", env.angles)):
                traj.setdefault(name, []).append(t.cpu().numpy())

    metrics = {name: float(np.mean(v)) for name, v in per_episode.items()}
    std = {name: float(np.std(v)) for name, v in per_episode.items()}
    # totals are more telling than per-episode means for counts
    for name in ("violations", "violations_when_feasible"):
        metrics[name] = float(np.sum(per_episode[name]))
    metrics["qp_solve_ms"] = float(np.mean(solve_ms))
    metrics["sps"] = env_steps / wall
    metrics["agent_sps"] = env_steps * env.n_agents / wall
    config = {"env": env_name, "env_args": env_args, "policy": policy if policy_obj is None else
              getattr(policy_obj, "name", type(policy_obj).__name__), "episodes": episodes, "seed": seed,
              "n_agents": env.n_agents, "max_steps": env.max_steps}
    info = {"machine": {"platform": platform.platform(), "processor": platform.processor(),
                        "torch": torch.__version__, "threads": torch.get_num_threads(), "device": str(device)}}
    trajectories = None
    if keep_trajectories:
        trajectories = {name: np.concatenate(parts) for name, parts in traj.items()}
        trajectories["agent_radius"] = np.array(env.cfg.agent_radius)
        trajectories["area_size"] = np.array(env.cfg.area_size)
    return RolloutResult(metrics, std, per_episode, config, trajectories, info)
