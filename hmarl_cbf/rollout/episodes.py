"""Evaluation rollouts: whole episodes of a batched env through skills and the safety layer.

:func:`run_episodes` runs ``episodes`` episodes (in parallel batches), every step:
skills end / start (the policy picks new ones), the policy gives QP parameters, the safety
layer turns them into certified controls, the env steps; every metric of METRICS.md is
accumulated from the env's own state and the layer's flags. Optionally the trajectories
are kept for plots, videos and ``.npz`` export.
"""

from __future__ import annotations

import math
import os
import platform
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from ..envs import get_env_entry, make_env
from ..metrics import CRASH_CAUSES, cause_rates
from .policies import POLICIES

#: trajectory entries that are the same for every episode (kept once)
_PER_ENV_STATIC = ("lane_polylines", "vehicle_length", "vehicle_width", "frames")


def pad_steps(parts: list[np.ndarray]) -> list[np.ndarray]:
    """Per-step arrays ``[B_k, T_k, ...]`` of successive batches padded with zeros to the longest
    ``T`` (MetaDrive's episodes end when their last vehicle finishes: batches differ in length;
    zeros make ``alive`` false past a batch's end)."""
    T = max(part.shape[1] for part in parts)
    return [np.pad(part, [(0, 0), (0, T - part.shape[1])] + [(0, 0)] * (part.ndim - 2)) for part in parts]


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
    video: bool = False,
) -> RolloutResult:
    """Run ``episodes`` episodes of ``env_name`` and measure them.

    Args:
        env_name: a registered LiDAR env.
        policy: a key of :data:`~.policies.POLICIES`: ``"uniform"`` (random skills, default QP
            parameters), ``"rules"`` (rule-based skills, driving suite), ``"metadrive-idm"``
            (MetaDrive's IDM drives, driving suite); ignored when
            ``policy_obj`` (an object with ``select_skills`` / ``qp_parameters``) is given.
        seed: seeds the env (batch ``k`` of ``batch`` episodes is reset with ``seed + k·batch``)
            and the policy. On MetaDrive episode ``e`` is then the episode of seed ``seed + e``
            whatever the batch (:func:`~hmarl_cbf.envs.metadrive.env.episode_seeds`), and the
            policy's random generator is the batch's.
        env_args: env arguments (validated by the env).
        batch: episodes run in parallel.
        keep_trajectories: also return ``positions [E, T, N, 2]``, ``headings [E, T, N]``,
            ``alive``, ``skills``, ``qp_feasible [E, T, N]`` (pre-step states ``s_0..s_{T−1}``),
            ``final_positions [E, N, 2]``, ``goals [E, N, 2]``, ``obstacle_centers / _sizes /
            _angles`` and ``agent_radius`` (LiDAR suite; see each env's ``trajectory_frame`` and
            ``trajectory_static``), ``lane_polylines``, ``vehicle_length / _width`` (driving suite).
        video: also record the first episode with the simulator's own renderer where the env
            has one (MetaDrive's top-down view): ``trajectories["frames"] [F, H, W, 3]``.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if policy_obj is None and policy not in POLICIES:
        raise ValueError(f"unknown policy {policy!r}; available: {', '.join(POLICIES)}")
    env_args = dict(env_args or {})
    if policy_obj is None:
        suites = getattr(POLICIES[policy], "suites", None)
        if suites is not None and get_env_entry(env_name).suite not in suites:
            raise ValueError(f"policy {policy!r} drives the {'/'.join(suites)} suite, not {env_name}; "
                             f"use --policy uniform there")
        env_args.update(getattr(POLICIES[policy], "env_args", {}))
    if get_env_entry(env_name).suite == "metadrive":  # one MetaDrive process per parallel episode
        in_process = str(env_args.get("processes", True)).lower() in ("false", "0")
        batch = 1 if in_process else min(batch, max(1, os.cpu_count() or 1))
    per_episode: dict[str, list[float]] = {}
    outcomes: list[dict] = []
    traj: dict[str, list[np.ndarray]] = {}
    stepped: set[str] = set()  # per-step arrays [B, T, ...]: MetaDrive's batches end at different T
    solve_ms, wall, env_steps = [], 0.0, 0
    n_batches = math.ceil(episodes / batch)
    for k in range(n_batches):
        B = min(batch, episodes - k * batch)
        env = make_env(env_name, num_envs=B, device=device, seed=seed + k * batch, **env_args)
        try:
            obs = env.reset(seed=seed + k * batch)
            skills, layer = env.make_skills(), env.make_safety_layer()
            gen = torch.Generator(device=env.device).manual_seed(seed * 1_000_003 + k)
            pol = policy_obj or POLICIES[policy](layer.spec.default(env.dtype).to(env.device), gen)
            if hasattr(pol, "bind"):
                pol.bind(env)
            if hasattr(pol, "use_generator"):
                pol.use_generator(gen)
            N, T = env.n_agents, env.episode_limit
            recorder = env.make_recorder()
            if video and k == 0 and hasattr(env, "start_recording"):
                env.start_recording()
            steps: dict[str, list[torch.Tensor]] = {}
            ended = torch.ones(B, N, dtype=torch.bool, device=env.device)
            start = time.perf_counter()
            with torch.no_grad():
                for _ in range(T):
                    avail = skills.availability(env)
                    skills.start(env, pol.select_skills(obs, avail), ended)
                    phi = pol.qp_parameters(obs, skills)
                    u, info = layer(env.safety_inputs(skills.clf_targets()), phi)
                    if keep_trajectories:
                        frame = {**env.trajectory_frame(), "skills": skills.skill.clone(),
                                 "qp_feasible": ~info.infeasible}
                        for name, t in frame.items():
                            steps.setdefault(name, []).append(t)
                    res = env.step(u)
                    obs = res.obs
                    recorder.record_step(res, info)
                    ended = skills.advance(env) | env.respawned
                    if bool(res.done.all()):
                        break
            wall += time.perf_counter() - start
            env_steps += B * len(recorder.diag.solve_ms)
            solve_ms.append(recorder.diag.mean_solve_ms())
            for name, v in recorder.per_env().items():
                per_episode.setdefault(name, []).extend(v.double().cpu().tolist())
            if hasattr(recorder, "outcomes"):
                outcomes.extend(recorder.outcomes(first_episode=k * batch))
            if keep_trajectories:
                for name, seq in steps.items():
                    traj.setdefault(name, []).append(torch.stack(seq, 1).cpu().numpy())
                    stepped.add(name)
                for name, t in env.trajectory_static().items():
                    value = t.cpu().numpy() if isinstance(t, torch.Tensor) else np.asarray(t)
                    traj.setdefault(name, []).append(value)
                if video and k == 0 and hasattr(env, "recorded_frames"):
                    traj["frames"] = [env.recorded_frames()]
        finally:
            env.close()

    with np.errstate(invalid="ignore"):  # inf / nan values (e.g. success-weighted time without a success)
        metrics = {name: float(np.mean(v)) for name, v in per_episode.items()}
        std = {name: float(np.std(v)) for name, v in per_episode.items()}
    # totals are more telling than per-episode means for counts
    for name in ("violations", "violations_when_feasible", "spawned", *(f"crashes_{c}" for c in CRASH_CAUSES)):
        if name in per_episode:
            metrics[name] = float(np.sum(per_episode[name]))
    metrics["qp_solve_ms"] = float(np.mean(solve_ms))
    metrics["sps"] = env_steps / wall
    metrics["agent_sps"] = env_steps * env.n_agents / wall
    config = {"env": env_name, "env_args": env_args, "policy": policy if policy_obj is None else
              getattr(policy_obj, "name", type(policy_obj).__name__), "episodes": episodes, "seed": seed,
              "batch_seeds": [seed + k * batch for k in range(n_batches)],
              "n_agents": env.n_agents, "max_steps": env.max_steps}
    info = {} if not outcomes else {"outcomes": outcomes, "causes": cause_rates(outcomes)}
    info["machine"] = {"platform": platform.platform(), "processor": platform.processor(),
                        "torch": torch.__version__, "threads": torch.get_num_threads(), "device": str(device)}
    trajectories = None
    if keep_trajectories:
        for name in stepped:
            traj[name] = pad_steps(traj[name])
        trajectories = {name: np.concatenate(parts) if parts[0].ndim >= 1 and name not in _PER_ENV_STATIC
                        else parts[0] for name, parts in traj.items()}
        for name in ("agent_radius", "area_size"):
            if hasattr(env.cfg, name):
                trajectories[name] = np.array(getattr(env.cfg, name))
        trajectories["skill_names"] = np.array(skills.names)
    return RolloutResult(metrics, std, per_episode, config, trajectories, info)
