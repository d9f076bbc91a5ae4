"""QMIX on semi-Markov skill transitions (paper eq. ``qvalue_high_level``), objectives only.

Skills end asynchronously (``τ_continue``): a *decision epoch* of an env is a step at which
at least one live agent picks a new skill; the others keep theirs. A transition runs from
one epoch to the next, ``k`` steps later: ``(s, z, R, k, s')`` with the joint skill ``z``
(chosen and continuing), ``R = Σ_{t<k} γ^t r_t`` and the target

    y = R + γ^k · (1 − done) · Q̄_tot(s', z'*),

where ``z'*`` maximises ``Q_tot(s', ·)`` over the skills of the agents that decide at ``s'``
(each its own available ones) while the continuing agents keep their skill (the max over
``Π_z`` of the paper; with a monotonic mixer it is the per-agent argmax). Agents not alive at
``s'`` (a vehicle that arrived or crashed and was not yet replaced) enter the mixer as 0, and
a row with no live agent at ``s'`` is terminal. ``Q̄`` uses the target networks, ``z'*`` the
online utilities (double Q-learning). With grouping every agent's group is a row with its
own mixer input and reward; without, the whole team is one row.

Tensors are ``[T, B, ...]`` (steps, envs) for :func:`skill_epochs` and flat over
transitions elsewhere.
"""

from __future__ import annotations

import torch


def skill_epochs(decide: torch.Tensor, alive: torch.Tensor, rewards: torch.Tensor, gamma: float, n: int = 1):
    """Decision epochs and their SMDP rewards.

    Args:
        decide, alive: ``[T, B, N]`` bool.
        rewards: ``[T, B, R]`` per-step reward of each row.
        n: epochs per transition (``n``-step targets over epochs: the transition runs to the
            ``n``-th next epoch, or to the end of the episode).

    Returns:
        ``epoch [T, B]`` bool (true at ``t = 0``), ``next_t [T, B]`` long (the step of the
        ``n``-th next epoch, ``T`` past the last one), ``ret [T, B, R]`` (``Σ γ^t r`` up to it)
        and ``k [T, B]`` (steps to it), the last three read at epochs only.
    """
    T = decide.shape[0]
    epoch = (decide & alive).any(-1)
    epoch[0] = True
    next_t = torch.empty(epoch.shape, dtype=torch.long, device=decide.device)
    ret, k = torch.zeros_like(rewards), torch.zeros(epoch.shape, dtype=rewards.dtype, device=rewards.device)
    nt = torch.full(epoch.shape[1:], T, dtype=torch.long, device=decide.device)
    acc, length = torch.zeros_like(rewards[0]), torch.zeros_like(k[0])
    for t in reversed(range(T)):
        cont = epoch[t + 1].logical_not() if t + 1 < T else torch.zeros_like(epoch[0])
        if t + 1 < T:
            nt = torch.where(epoch[t + 1], torch.full_like(nt, t + 1), nt)
        acc = rewards[t] + gamma * acc * cont.unsqueeze(-1).to(rewards.dtype)
        length = 1.0 + length * cont.to(rewards.dtype)
        ret[t], k[t], next_t[t] = acc, length, nt
    one = (next_t, ret, k)
    for _ in range(n - 1):  # extend every transition by the next one: R ← R + γ^k R_next, k ← k + k_next
        n_t, r_n, k_n = (torch.cat([x, torch.zeros_like(x[:1]) + pad], 0)
                         for x, pad in zip(one, (T, 0.0, 0.0), strict=True))  # row T: past the end
        b = torch.arange(epoch.shape[1], device=decide.device).expand_as(next_t)
        ret = ret + (gamma ** k).unsqueeze(-1) * r_n[next_t, b]
        k = k + k_n[next_t, b]
        next_t = n_t[next_t, b]
    return epoch, next_t, ret, k


def conditional_greedy(q: torch.Tensor, available: torch.Tensor, decide: torch.Tensor, current: torch.Tensor):
    """``[..., N]`` skills: the best available one for deciding agents, ``current`` for the rest.

    ``q [..., N, S]`` utilities, ``available [..., N, S]`` bool, ``decide [..., N]`` bool."""
    best = q.masked_fill(~available, -torch.inf).argmax(-1)
    return torch.where(decide, best, current)


def row_inputs(q_taken: torch.Tensor, alive: torch.Tensor, members: torch.Tensor):
    """Mixer input of every row: ``[..., R, N]`` utilities with non-members and absent agents 0,
    and the ``[..., R, N]`` mask. ``q_taken, alive [..., N]``; ``members [..., R, N]`` bool."""
    mask = members & alive.unsqueeze(-2)
    return q_taken.unsqueeze(-2) * mask.to(q_taken.dtype), mask


def smdp_q_targets(ret: torch.Tensor, k: torch.Tensor, next_q_tot: torch.Tensor, done: torch.Tensor, gamma: float):
    """``y = R + γ^k (1 − done) Q̄_tot(s', z'*)``; ``ret, next_q_tot, done [..., R]``, ``k [...]``."""
    return ret + (gamma ** k).unsqueeze(-1) * done.logical_not().to(ret.dtype) * next_q_tot
