"""Training-data collection with asynchronous skill termination (paper Algorithm 1).

One iteration runs one episode of every env of the batch. At each step agents whose skill
ended (all at ``t = 0``) pick a new one; agents whose skill continues are not re-decided
(their high-level sample is discarded and masked out of the data). Every agent samples QP
parameters, the safety layer certifies, the env steps. :func:`rollout_steps` returns the
per-step tensors; the algorithm turns them into its training data (``agent.make_batch``:
flat PPO samples with advantages for the on-policy variant, replay transitions for the
off-policy one), so collection is shared and only the objectives differ.
"""

from __future__ import annotations

import torch

from ..safety import SafetyInputs


def spatial_groups(positions: torch.Tensor, area_size: float, group_size: int) -> torch.Tensor:
    """``[B, N, N]`` bool membership (``[b, i, k]``: agents ``i`` and ``k`` share a group):
    agents sorted by the angle of their position around the arena centre, cut into
    consecutive groups of ``group_size`` (see :class:`~hmarl_cbf.config.GroupingConfig`)."""
    c = positions - 0.5 * area_size
    order = torch.atan2(c[..., 1], c[..., 0]).argsort(-1)  # [B, N]
    rank = order.argsort(-1)  # position of each agent in the angular order
    gid = torch.div(rank, group_size, rounding_mode="floor")
    return gid.unsqueeze(-1) == gid.unsqueeze(-2)


def high_level_reward(reward: torch.Tensor, clearances: dict[str, torch.Tensor], switched: torch.Tensor, rc,
                      members: torch.Tensor | None = None, agent_reward: torch.Tensor | None = None) -> torch.Tensor:
    """``[B, N]`` high-level reward of one step (paper eq. ``stage_cost``): the team's env
    reward ``[B]`` plus ``cbf_penalty · Σ_i Σ_families min(c_i, 0)`` over every agent's true
    clearances ``[B, N]`` (NaN and ±inf count as 0), minus ``skill_switch_cost`` times the
    fraction of agents that ``switched`` to another skill, the same for every agent. With
    grouping (``members [B, N, N]``, eq. ``policy_grouping``) each agent gets its group's sum of
    ``agent_reward [B, N] + cbf_penalty · Σ_families min(c, 0) − skill_switch_cost · switched / N``."""
    B, N = switched.shape
    penalty = sum(c.clamp(max=0.0).nan_to_num(0.0, 0.0, 0.0) for c in clearances.values())
    switched = switched.to(reward.dtype)
    if members is not None:
        per_agent = agent_reward + rc.cbf_penalty * penalty - rc.skill_switch_cost * switched / N
        return (members.to(reward.dtype) @ per_agent.unsqueeze(-1)).squeeze(-1)
    team = reward + rc.cbf_penalty * penalty.sum(-1) - rc.skill_switch_cost * switched.mean(-1)
    return team.unsqueeze(-1).expand(B, N)


def low_level_reward(intrinsic: torch.Tensor, infeasible: torch.Tensor, rc) -> torch.Tensor:
    """``[B, N]`` low-level reward: the env's intrinsic reward minus ``infeasible_penalty`` for
    each agent whose hard QP was infeasible this step."""
    return intrinsic - rc.infeasible_penalty * infeasible.to(intrinsic.dtype)


def rollout_steps(env, skills, layer, agent, cfg, generator: torch.Generator):
    """Run one episode of every env with the agent's (exploring) policy.

    Episodes run until every env's has ended (at most ``env.episode_limit`` steps; an env whose
    episode ended first has no live agents in the remaining steps). Returns ``(steps, stats)``;
    ``stats["train/env_steps"]`` counts the steps of the envs still running. ``steps`` holds
    ``[T, B, N, ...]`` tensors: ``obs, state``
    (``[T, B, Ds]``), ``avail, z`` (the skill each agent runs at ``t``), ``elapsed`` (its steps
    so far, 0 when it starts at ``t``), ``logp_z, decide,
    low_obs, raw`` (the low level's action, :meth:`~hmarl_cbf.algos.base.HierarchicalAgent.act_low`:
    unconstrained QP parameters, or with ``through_qp`` the control sample), ``logp_phi`` (its
    log-probability), ``alive, r_h`` (extrinsic reward: the env's plus the CBF penalty minus
    the switch cost; with grouping the agent's group reward), ``r_l`` (intrinsic reward minus
    the infeasible-QP penalty),
    ``terminal`` (the agent's episode ended with step ``t``); ``members [B, N, N]`` (the groups,
    all-true without grouping); ``qp_inputs`` (a ``[T, B, N, ...]`` :class:`~hmarl_cbf.safety.SafetyInputs`,
    for agents that store them); and the state after the last step: ``final_obs, final_state,
    final_low_obs, final_z, final_elapsed, final_decide, final_alive, final_avail``.
    """
    rc = cfg.reward
    B, N, T = env.num_envs, env.n_agents, env.episode_limit
    keys = ("obs", "state", "avail", "z", "elapsed", "logp_z", "decide", "low_obs", "raw", "logp_phi", "alive", "r_h",
            "r_l", "terminal")
    buf: dict[str, list[torch.Tensor]] = {k: [] for k in keys}
    qp_inputs: list[SafetyInputs] = []
    recorder = env.make_recorder()
    layer.reset_warm_start()
    obs = env.observation()
    decide = torch.ones(B, N, dtype=torch.bool, device=env.device)
    prev_skill = torch.full((B, N), -1, dtype=torch.long, device=env.device)
    grouping = cfg.grouping.enabled
    members = (env.group_members(cfg.grouping.group_size) if grouping
               else torch.ones(B, N, N, dtype=torch.bool, device=env.device))
    over = torch.zeros(B, dtype=torch.bool, device=env.device)
    env_steps = 0  # steps of the envs whose episode was still running
    with torch.no_grad():
        for _ in range(T):
            avail = skills.availability(env)
            z, logp_z = agent.select_skills(obs, avail, generator=generator)
            skills.start(env, z, decide)
            low = agent.low_obs(obs, skills)
            target = skills.target.clone()
            pre = env.intrinsic_pre()
            inputs = env.safety_inputs(skills.clf_targets())
            u, info, raw, logp_phi = agent.act_low(low, inputs, layer, generator)
            if agent.stores_qp_inputs:
                qp_inputs.append(inputs.map(torch.clone))  # the env may reuse its arrays
            alive = env.alive.clone()
            for k, v in (("obs", obs), ("state", env.global_state()), ("avail", avail), ("z", skills.skill.clone()),
                         ("elapsed", skills.elapsed.clone()), ("logp_z", logp_z), ("decide", decide),
                         ("low_obs", low), ("raw", raw), ("logp_phi", logp_phi), ("alive", alive)):
                buf[k].append(v)
            r_agents = env.agent_rewards(u) if grouping else None  # None: the env reports them with the step
            res = env.step(u)
            obs = res.obs
            if grouping and r_agents is None:
                r_agents = res.info["agent_reward"]
            terminal = res.info.get("agent_done", torch.zeros_like(alive)) & alive
            recorder.record_step(res, info)
            switched = decide & (skills.skill != prev_skill)
            buf["r_h"].append(high_level_reward(res.reward, recorder.clearances, switched, rc,
                                                members if grouping else None, r_agents))
            buf["r_l"].append(low_level_reward(env.intrinsic_reward(u, target, pre, rc), info.infeasible, rc))
            buf["terminal"].append(terminal)
            prev_skill = skills.skill.clone()
            decide = skills.advance(env) | env.respawned
            env_steps += int((~over).sum())
            over |= res.done
            if bool(over.all()):  # episodes of different lengths (MetaDrive's): until the last ends
                break
        steps = {k: torch.stack(v) for k, v in buf.items()}  # [T, B, N, ...]
        if qp_inputs:  # and the state after the last step's (the off-policy critics' next action)
            steps["qp_inputs"] = SafetyInputs.stack(qp_inputs)
            steps["final_qp_inputs"] = env.safety_inputs(skills.clf_targets()).map(torch.clone)
        steps.update(members=members, final_obs=obs, final_state=env.global_state(),
                     final_low_obs=agent.low_obs(obs, skills), final_z=skills.skill.clone(),
                     final_elapsed=skills.elapsed.clone(), final_decide=decide,
                     final_alive=env.alive.clone(), final_avail=skills.availability(env))

    per_env = recorder.per_env()
    stats = {f"train/{k}": float(v.double().mean()) for k, v in per_env.items()}
    stats["train/violations"] = float(per_env["violations"].sum())
    stats["train/violations_when_feasible"] = float(per_env["violations_when_feasible"].sum())
    stats["train/extrinsic_return"] = float(steps["r_h"].sum(0).mean())
    stats["train/intrinsic_reward"] = float(steps["r_l"].mean())
    stats["train/qp_solve_ms"] = recorder.diag.mean_solve_ms()
    stats["train/env_steps"] = float(env_steps)
    stats["train/episode_steps"] = float(len(buf["r_h"]))
    return steps, stats


def collect(env, skills, layer, agent, cfg, generator: torch.Generator, keep_steps: bool = False):
    """One episode of every env turned into the agent's training data: ``(batch, stats)``
    (``keep_steps``: also the per-step tensors and the algorithm's intermediate results under
    ``batch["steps"]``, for inspection)."""
    steps, stats = rollout_steps(env, skills, layer, agent, cfg, generator)
    batch, extra_stats, extra_steps = agent.make_batch(steps)
    stats.update(extra_stats)
    if keep_steps:
        batch["steps"] = {**steps, **extra_steps}
    return batch, stats
