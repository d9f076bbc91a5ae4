"""Dual active-set method (Goldfarb–Idnani) specialised to two variables.

Starting from the unconstrained minimiser, each iteration adds the most violated row ``q``
and moves to the exact optimum of the problem restricted to the rows ``A ∪ {q}`` (``A`` the
current active set, at most two rows): that optimum has ``q`` active, so it is one of the
KKT points of ``{q}``, ``{i, q}``, ``{j, q}`` and is found by checking those three. The cost
strictly increases at every iteration, so the method cannot cycle; it needs a handful of
iterations of ``O(M)`` work per problem, against ``O(M³)`` for full enumeration.
Problems it cannot settle (infeasible, degenerate, iteration cap) are returned as unresolved;
the caller hands them to exact enumeration, which decides them.
"""

from __future__ import annotations

import torch

from .enumeration import SINGULAR_PIVOT


def _gather(t: torch.Tensor, i: torch.Tensor) -> torch.Tensor:
    return torch.gather(t, 1, i.unsqueeze(1)).squeeze(1)


def _step(x, i1, i2, done, failed, a0, W, Pd, Pf, r, Gs, hs, tol: float, tiny: float, consts):
    """One iteration for every problem (frozen where ``done | failed``)."""
    B, M, _ = Gs.shape
    none, ar, is_single, has_slot = consts
    # tiny matrix products are written out: n = 2 (batched bmm of 2-vectors is slow on CPU)
    viol = Gs[..., 0] * x[:, :1] + Gs[..., 1] * x[:, 1:] - hs
    vmax, q = viol.max(-1)
    done = done | (vmax <= tol)
    live = ~done & ~failed
    # candidate active sets {q}, {i1, q}, {i2, q}: "other" rows o (q itself for the single)
    A = torch.stack([i1, i2], -1)  # [B,2]
    hasA = A >= 0
    Ac = A.clamp(min=0)
    o = torch.cat([q.unsqueeze(-1), Ac], -1)  # [B,3]
    pqq = _gather(Pd, q)
    poo = torch.gather(Pd, 1, o)
    poq = torch.gather(Pf, 1, o * M + q.unsqueeze(-1))
    rq, ro = _gather(r, q), torch.gather(r, 1, o)
    det = poo * pqq.unsqueeze(-1) - poq * poq
    ok = (pqq > tiny).unsqueeze(-1) & (is_single | (det > SINGULAR_PIVOT * poo * pqq.unsqueeze(-1)))
    inv = 1.0 / torch.where(ok & ~is_single, det, torch.ones_like(det))
    lam_o = (pqq.unsqueeze(-1) * ro - poq * rq.unsqueeze(-1)) * inv
    lam_o = torch.where(is_single, torch.zeros_like(det), lam_o)
    lam_q = torch.where(is_single, (rq / torch.where(pqq > tiny, pqq, torch.ones_like(pqq))).unsqueeze(-1),
                        (poo * rq.unsqueeze(-1) - poq * ro) * inv)
    Wq = torch.gather(W, 1, q.view(B, 1, 1).expand(B, 1, 2))  # [B,1,2]
    Wo = torch.gather(W, 1, o.unsqueeze(-1).expand(B, 3, 2))  # [B,3,2]
    xc = a0.unsqueeze(1) - lam_o.unsqueeze(-1) * Wo - lam_q.unsqueeze(-1) * Wq  # [B,3,2]
    GA = torch.gather(Gs, 1, Ac.unsqueeze(-1).expand(B, 2, 2))
    hA = torch.gather(hs, 1, Ac)
    vA = xc[..., :1] * GA[:, None, :, 0] + xc[..., 1:] * GA[:, None, :, 1] - hA.unsqueeze(1)
    feas = ((vA <= tol) | ~hasA.unsqueeze(1)).all(-1)
    dual = (lam_o >= -tol) & (lam_q >= -tol)
    valid = ok & dual & feas & (has_slot | torch.cat([hasA[:, :1], hasA], -1))
    found = valid.any(-1)
    k = valid.to(torch.int8).argmax(-1)  # first valid candidate
    failed = failed | (live & ~found)
    step = (live & found).unsqueeze(-1)
    x = torch.where(step, xc[ar, k], x)
    i1 = torch.where(step.squeeze(-1), o[ar, k], i1)
    i2 = torch.where(step.squeeze(-1), torch.where(k == 0, none, q), i2)
    return x, i1, i2, done, failed, live


def solve_dual_active_set_2d(H, F, G, h, tol: float = 1e-9, max_iter: int | None = None):
    """Optimal active sets of a batch of 2-variable QPs.

    Args:
        H ``[B,2,2]`` PD symmetric, F ``[B,2]``, G ``[B,M,2]``, h ``[B,M]`` (float64, finite).

    Returns:
        ``idx [B,2]`` active rows (``-1`` padded) and ``resolved [B]`` (bool): where False the
        problem was not settled here and must go to :func:`solve_enumeration`. The loop stops
        early once at most ``B/64`` problems are still iterating (those count as unresolved).
    """
    B, M, n = G.shape
    assert n == 2, "solve_dual_active_set_2d is for two variables"
    dev, dt = G.device, G.dtype
    L, _ = torch.linalg.cholesky_ex(H)
    Hinv = torch.cholesky_inverse(L)
    a0 = -(Hinv @ F.unsqueeze(-1)).squeeze(-1)
    W = G @ Hinv  # [B,M,2]
    P = W @ G.transpose(1, 2)  # [B,M,M]
    r = (G @ a0.unsqueeze(-1)).squeeze(-1) - h
    scale = 1.0 + h.abs() + G.abs().sum(-1) * (1.0 + a0.abs().amax(-1, keepdim=True))
    Gs, hs = G / scale.unsqueeze(-1), h / scale
    tiny = torch.finfo(dt).tiny ** 0.5
    none = torch.full((B,), -1, dtype=torch.long, device=dev)
    i1, i2 = none.clone(), none.clone()
    if M == 0:
        return torch.stack([i1, i2], -1), torch.ones(B, dtype=torch.bool, device=dev)
    x = a0.clone()
    done = torch.zeros(B, dtype=torch.bool, device=dev)
    failed = torch.zeros(B, dtype=torch.bool, device=dev)
    Pd = P.diagonal(dim1=1, dim2=2)
    Pf = P.flatten(1)
    is_single = torch.tensor([[True, False, False]], device=dev)
    consts = (none, torch.arange(B, device=dev), is_single, is_single)
    # Stop when few problems are left: they go to enumeration, cheaper than more iterations.
    leftover = max(1, B // 64)
    for _ in range(max_iter or 3 * M + 3):
        x, i1, i2, done, failed, live = _step(x, i1, i2, done, failed, a0, W, Pd, Pf, r, Gs, hs,
                                              tol, tiny, consts)
        if int(live.sum()) <= leftover and (max_iter is None):
            break
    resolved = done & ~failed
    return torch.stack([i1, i2], -1), resolved
