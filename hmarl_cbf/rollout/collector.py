"""Training-data collection with asynchronous skill termination (paper Algorithm 1).

One iteration runs one episode of every env of the batch. At each step agents whose skill
ended (all at ``t = 0``) pick a new one; agents whose skill continues are not re-decided
(their high-level sample is discarded and masked out of the data). Every agent samples QP
parameters, the safety layer certifies, the env steps. The result holds flat high-level
samples (one per decision) and flat low-level samples (one per agent-step) with their
advantages and returns, plus the episode's metrics and safety diagnostics.
"""

from __future__ import annotations

import torch

from ..algos.smdp import gae, revised_low_reward, segment_values, smdp_gae


def spatial_groups(positions: torch.Tensor, area_size: float, group_size: int) -> torch.Tensor:
    """``[B, N, N]`` bool membership (``[b, i, k]``: agents ``i`` and ``k`` share a group):
    agents sorted by the angle of their position around the arena centre, cut into
    consecutive groups of ``group_size`` (see :class:`~hmarl_cbf.config.GroupingConfig`)."""
    c = positions - 0.5 * area_size
    order = torch.atan2(c[..., 1], c[..., 0]).argsort(-1)  # [B, N]
    rank = order.argsort(-1)  # position of each agent in the angular order
    gid = torch.div(rank, group_size, rounding_mode="floor")
    return gid.unsqueeze(-1) == gid.unsqueeze(-2)


def collect(env, skills, layer, agent, cfg, generator: torch.Generator, keep_steps: bool = False):
    """Collect one episode of every env; returns ``(batch, stats)`` (``keep_steps``: also the
    per-step ``[T, B, N, ...]`` tensors under ``batch["steps"]``, for inspection).

    ``batch`` keys: ``hl_obs, hl_available, hl_action, hl_logp, hl_adv, hl_ret, hl_critic_in``
    (decisions) and ``ll_obs, ll_action, ll_logp, ll_adv, ll_ret`` (agent-steps).
    """
    rc, pc = cfg.reward, cfg.ppo
    B, N, T = env.num_envs, env.n_agents, env.max_steps
    keys = ("obs", "avail", "z", "logp_z", "decide", "crit", "v_h", "low_obs", "raw", "logp_phi", "v_l",
            "r_h", "r_l", "alive", "terminal")
    buf: dict[str, list[torch.Tensor]] = {k: [] for k in keys}
    recorder = env.make_recorder()
    obs = env.observation()
    decide = torch.ones(B, N, dtype=torch.bool, device=env.device)
    prev_skill = torch.full((B, N), -1, dtype=torch.long, device=env.device)
    grouping = cfg.grouping.enabled
    members = env.group_members(cfg.grouping.group_size) if grouping else None
    with torch.no_grad():
        for _ in range(T):
            avail = skills.availability(env)
            z, logp_z = agent.select_skills(obs, avail, generator=generator)
            skills.start(env, z, decide)
            crit = agent.high_critic_input(obs, env.global_state(), members)
            low = agent.low_obs(obs, skills)
            phi, raw, logp_phi = agent.sample_qp_parameters(low, generator=generator)
            alive = env.alive.clone()
            for k, v in (("obs", obs), ("avail", avail), ("z", skills.skill.clone()), ("logp_z", logp_z),
                         ("decide", decide), ("crit", crit), ("v_h", agent.high_critic(crit)), ("low_obs", low),
                         ("raw", raw), ("logp_phi", logp_phi), ("v_l", agent.low_critic(low)), ("alive", alive)):
                buf[k].append(v)
            target = skills.target.clone()
            pre = env.intrinsic_pre()
            u, info = layer(env.safety_inputs(skills.clf_targets()), phi)
            r_agents = env.agent_rewards(u) if grouping else None  # None: the env reports them with the step
            res = env.step(u)
            obs = res.obs
            if grouping and r_agents is None:
                r_agents = res.info["agent_reward"]
            terminal = res.info.get("agent_done", torch.zeros_like(alive)) & alive
            recorder.record_step(res, info)
            pen_agents = sum(c.clamp(max=0.0).nan_to_num(0.0, 0.0, 0.0) for c in recorder.clearances.values())
            switched = (decide & (skills.skill != prev_skill)).to(obs.dtype)
            if grouping:  # the group's reward: the sum over its members (eq. policy_grouping)
                m = members.to(obs.dtype)
                r_h = m @ (r_agents + rc.cbf_penalty * pen_agents - rc.skill_switch_cost * switched
                           / env.n_agents).unsqueeze(-1)
                r_h = r_h.squeeze(-1)
            else:
                r_h = (res.reward + rc.cbf_penalty * pen_agents.sum(-1)
                       - rc.skill_switch_cost * switched.mean(-1)).unsqueeze(-1).expand(B, N)
            buf["r_h"].append(r_h)
            buf["r_l"].append(env.intrinsic_reward(u, target, pre, rc))
            buf["terminal"].append(terminal)
            prev_skill = skills.skill.clone()
            decide = skills.advance(env) | env.respawned
        last_h = agent.high_critic(agent.high_critic_input(obs, env.global_state(), members))
        last_l = agent.low_critic(agent.low_obs(obs, skills))

    S = {k: torch.stack(v) for k, v in buf.items()}  # [T, B, N, ...]
    term = S["terminal"] if bool(S["terminal"].any()) else None
    adv_h, ret_h, k_h = smdp_gae(S["r_h"], S["decide"], S["v_h"], last_h, pc.gamma, pc.gae_lambda, term)
    seg_adv = segment_values(adv_h, S["decide"])
    r_rev = revised_low_reward(seg_adv, S["r_l"], rc.revised_lambda, N)
    adv_l, ret_l = gae(r_rev, S["v_l"], last_l, pc.gamma, pc.gae_lambda, term)
    live = S["alive"]  # empty slots (between a vehicle's end and the next spawn) are not trained on
    d = S["decide"] & live
    batch = {
        "hl_obs": S["obs"][d], "hl_available": S["avail"][d], "hl_action": S["z"][d], "hl_logp": S["logp_z"][d],
        "hl_adv": adv_h[d], "hl_ret": ret_h[d], "hl_critic_in": S["crit"][d],
        "ll_obs": S["low_obs"][live], "ll_action": S["raw"][live],
        "ll_logp": S["logp_phi"][live], "ll_adv": adv_l[live], "ll_ret": ret_l[live],
    }
    if keep_steps:
        batch["steps"] = {**S, "hl_adv": adv_h, "seg_adv": seg_adv, "r_rev": r_rev}
    per_env = recorder.per_env()
    stats = {f"train/{k}": float(v.double().mean()) for k, v in per_env.items()}
    stats["train/violations"] = float(per_env["violations"].sum())
    stats["train/violations_when_feasible"] = float(per_env["violations_when_feasible"].sum())
    stats["train/extrinsic_return"] = float(S["r_h"].sum(0).mean())
    stats["train/intrinsic_reward"] = float(S["r_l"].mean())
    stats["train/skill_length"] = float(k_h[d].mean()) if bool(d.any()) else 0.0
    stats["train/decisions"] = int(d.sum())
    stats["train/qp_solve_ms"] = recorder.diag.mean_solve_ms()
    return batch, stats
