"""Returns and advantages on semi-Markov (skill-level) and per-step data.

High level (paper eqs. ``value_fcn``, ``action_value_fcn``, ``pg_high_level``): every agent
decides a new skill only when its own skill ended, so its decisions form a sequence of
segments of ``k`` steps. A segment's reward is ``R = Σ_{t<k} γ^t r_t``, it bootstraps with
``γ^k V(s_next decision)``, and GAE runs over decisions with factor ``γ^k λ``:

    δ_j = R_j + γ^{k_j} V_{j+1} − V_j,     A_j = δ_j + γ^{k_j} λ A_{j+1}.

All functions take ``[T, B, N]`` tensors (time, envs, agents) and loop over ``T`` only.
"""

from __future__ import annotations

import torch


def smdp_gae(rewards, decide, values, last_value, gamma: float, lam: float, terminal=None):
    """High-level advantages and returns at decision steps.

    Args:
        rewards: ``[T, B, N]`` per-step extrinsic reward seen by each agent.
        decide: ``[T, B, N]`` bool, a new skill starts at step ``t`` (must be true at ``t = 0``).
        values: ``[T, B, N]`` critic values (only read at decision steps).
        last_value: ``[B, N]`` value of the state after the last step (bootstrap; 0 if terminal).
        terminal: optional ``[T, B, N]`` bool, the agent's episode ended with step ``t`` (a
            vehicle that arrived or crashed; its slot's next decision belongs to a new agent):
            nothing after it is bootstrapped.

    Returns:
        ``adv, ret, k`` — ``[T, B, N]``, nonzero only at decision steps: the advantage, the
        λ-return target ``A + V`` and the segment length ``k`` in steps.
    """
    T = rewards.shape[0]
    if not bool(decide[0].all()):
        raise ValueError("every agent must decide at t = 0")
    adv, ret, length = torch.zeros_like(rewards), torch.zeros_like(rewards), torch.zeros_like(rewards)
    seg_ret = torch.zeros_like(rewards[0])
    seg_len = torch.zeros_like(rewards[0])
    next_v, next_adv = last_value.to(rewards.dtype), torch.zeros_like(rewards[0])
    for t in reversed(range(T)):
        cont = decide[t + 1].logical_not().to(rewards.dtype) if t + 1 < T else torch.zeros_like(seg_ret)
        if terminal is not None:
            end = terminal[t]
            cont = cont * end.logical_not().to(rewards.dtype)
            next_v = torch.where(end, torch.zeros_like(next_v), next_v)
            next_adv = torch.where(end, torch.zeros_like(next_adv), next_adv)
        seg_ret = rewards[t] + gamma * seg_ret * cont
        seg_len = 1.0 + seg_len * cont
        gk = gamma ** seg_len
        a = seg_ret + gk * next_v - values[t] + gk * lam * next_adv
        d = decide[t]
        adv[t] = torch.where(d, a, torch.zeros_like(a))
        ret[t] = torch.where(d, a + values[t], torch.zeros_like(a))
        length[t] = torch.where(d, seg_len, torch.zeros_like(a))
        next_v = torch.where(d, values[t], next_v)
        next_adv = torch.where(d, a, next_adv)
    return adv, ret, length


def segment_values(x, decide):
    """Broadcast a per-decision quantity ``x [T, B, N]`` to every step of its segment."""
    out = torch.empty_like(x)
    cur = x[0]
    for t in range(x.shape[0]):
        cur = torch.where(decide[t], x[t], cur)
        out[t] = cur
    return out


def gae(rewards, values, last_value, gamma: float, lam: float, terminal=None):
    """Per-step GAE ``[T, ...]``, bootstrapping ``last_value``; ``terminal [T, ...]`` (optional)
    marks steps after which the agent's episode ended (no bootstrap across them)."""
    T = rewards.shape[0]
    adv = torch.zeros_like(rewards)
    next_adv = torch.zeros_like(rewards[0])
    next_v = last_value
    for t in reversed(range(T)):
        keep = 1.0 if terminal is None else terminal[t].logical_not().to(rewards.dtype)
        delta = rewards[t] + gamma * next_v * keep - values[t]
        next_adv = delta + gamma * lam * next_adv * keep
        adv[t] = next_adv
        next_v = values[t]
    return adv, adv + values


def revised_low_reward(segment_advantage, intrinsic, lam: float, n_agents: int):
    """Paper eq. ``revised_low_reward``: ``λ A_H(s_t', z_t') / N + (1 − λ) r_L`` per step, with
    ``A_H`` the high-level advantage of the skill the agent is executing (started at ``t'``)."""
    return lam * segment_advantage / n_agents + (1.0 - lam) * intrinsic


def high_level_targets(steps: dict, values, last_value, gamma: float, lam: float, revised_lambda: float):
    """What both variants derive from one rollout (:func:`~hmarl_cbf.rollout.collector.rollout_steps`
    tensors) and per-agent high-level values ``values [T, B, N]`` / ``last_value [B, N]`` (the
    critic on-policy, ``max Q_tot`` off-policy): the SMDP advantages and returns, the running
    skill's advantage at every step, the revised low-level reward and the decision statistics.

    Returns ``(out, stats)`` with ``out`` keys ``adv_h, ret_h, seg_adv, r_rev, terminal``
    (``terminal``: ``None`` when no agent's episode ended).
    """
    S = steps
    term = S["terminal"] if bool(S["terminal"].any()) else None
    adv_h, ret_h, k_h = smdp_gae(S["r_h"], S["decide"], values, last_value, gamma, lam, term)
    seg_adv = segment_values(adv_h, S["decide"])
    r_rev = revised_low_reward(seg_adv, S["r_l"], revised_lambda, S["r_h"].shape[-1])
    d = S["decide"] & S["alive"]
    stats = {"train/skill_length": float(k_h[d].mean()) if bool(d.any()) else 0.0, "train/decisions": int(d.sum())}
    return {"adv_h": adv_h, "ret_h": ret_h, "seg_adv": seg_adv, "r_rev": r_rev, "terminal": term}, stats
