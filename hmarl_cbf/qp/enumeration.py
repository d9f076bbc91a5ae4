"""Exact batched QP solve by enumerating active sets (small ``n``).

The optimum of a strictly convex QP with ``n`` variables is the KKT point of some
linearly independent active set of at most ``n`` rows. For every candidate set ``S``
(all subsets of size ``0..n`` of the ``M`` stacked rows) we solve the reduced system
``P_SS λ_S = r_S`` with ``P = Ḡ H⁻¹ Ḡᵀ``, ``r = Ḡ a₀ − h̄`` and ``a₀ = −H⁻¹F``; the candidate
point is ``a = a₀ − H⁻¹ G_Sᵀ λ_S``. Among candidates that are primal feasible and dual
feasible (``λ_S ≥ 0``) the one of lowest cost wins; none primal feasible means the
problem is infeasible. Everything is vectorised over (problem, candidate); the batch
is processed in chunks to bound memory. Exact to rounding in float64.
"""

from __future__ import annotations

import itertools
from functools import lru_cache
from math import comb

import torch

from .status import QPStatus

#: Candidates whose reduced system has (normalised) pivots below this are singular.
SINGULAR_PIVOT = 1e-12
#: Largest number of elements of one [chunk, candidates, rows] work tensor.
MAX_WORK_ELEMENTS = 1 << 23


def n_candidates(n_rows: int, n: int) -> int:
    """Number of active sets of size ``0..n`` among ``n_rows`` rows."""
    return sum(comb(n_rows, k) for k in range(min(n, n_rows) + 1))


@lru_cache(maxsize=64)
def _subsets_cpu(n_rows: int, k: int) -> torch.Tensor:
    return torch.tensor(list(itertools.combinations(range(n_rows), k)), dtype=torch.long)


def subsets(n_rows: int, k: int, device: torch.device) -> torch.Tensor:
    """All ``k``-subsets of ``range(n_rows)`` as ``[C, k]`` long tensor on ``device``."""
    return _subsets_cpu(n_rows, k).to(device)


def _reduced_solve(P_SS: torch.Tensor, r_S: torch.Tensor):
    """Solve ``P_SS λ = r_S`` for a batch of small PSD systems ``[..., k, k]``.

    Returns ``(λ [..., k], ok [...])``; ``ok`` is False for (numerically) singular systems.
    """
    k = P_SS.shape[-1]
    diag = P_SS.diagonal(dim1=-2, dim2=-1)
    tiny = torch.finfo(P_SS.dtype).tiny ** 0.5
    if k == 1:
        p = diag[..., 0]
        ok = p > tiny
        lam = r_S / torch.where(ok, p, torch.ones_like(p)).unsqueeze(-1)
        return lam, ok
    if k == 2:
        a, b, d = P_SS[..., 0, 0], P_SS[..., 0, 1], P_SS[..., 1, 1]
        det = a * d - b * b
        ok = (a > tiny) & (d > tiny) & (det > SINGULAR_PIVOT * a * d)
        inv_det = 1.0 / torch.where(ok, det, torch.ones_like(det))
        r1, r2 = r_S[..., 0], r_S[..., 1]
        lam = torch.stack([(d * r1 - b * r2) * inv_det, (a * r2 - b * r1) * inv_det], -1)
        return lam, ok
    scale = diag.clamp(min=tiny).rsqrt()
    C = P_SS * scale.unsqueeze(-1) * scale.unsqueeze(-2)
    L, info = torch.linalg.cholesky_ex(C)
    piv = L.diagonal(dim1=-2, dim2=-1)
    ok = (info == 0) & (diag > tiny).all(-1) & (piv.square().amin(-1) > SINGULAR_PIVOT)
    eye = torch.eye(k, dtype=L.dtype, device=L.device)
    L = torch.where(ok[..., None, None], L, eye)
    y = torch.cholesky_solve((r_S * scale).unsqueeze(-1), L).squeeze(-1)
    return y * scale, ok


def _candidates(k, M, P, r, a0, W, device):
    """Multipliers, validity and points of all ``k``-row active sets.

    Returns ``lam [b,C,k]``, ``ok [b,C]`` (nonsingular), ``a [b,C,n]`` and ``r_S [b,C,k]``.
    """
    if k == 1:
        lam, ok = _reduced_solve(P.diagonal(dim1=1, dim2=2).unsqueeze(-1).unsqueeze(-1), r.unsqueeze(-1))
        return lam, ok, a0.unsqueeze(1) - lam * W, r.unsqueeze(-1)
    S = subsets(M, k, device)
    if k == 2:
        i, j = S[:, 0], S[:, 1]
        diag = P.diagonal(dim1=1, dim2=2)
        pa, pd = diag.index_select(1, i), diag.index_select(1, j)
        pb = P.flatten(1).index_select(1, i * M + j)
        det = pa * pd - pb * pb
        tiny = torch.finfo(P.dtype).tiny ** 0.5
        ok = (pa > tiny) & (pd > tiny) & (det > SINGULAR_PIVOT * pa * pd)
        inv_det = 1.0 / torch.where(ok, det, torch.ones_like(det))
        r1, r2 = r.index_select(1, i), r.index_select(1, j)
        l1, l2 = (pd * r1 - pb * r2) * inv_det, (pa * r2 - pb * r1) * inv_det
        a = a0.unsqueeze(1) - l1.unsqueeze(-1) * W.index_select(1, i)
        a = a - l2.unsqueeze(-1) * W.index_select(1, j)
        return torch.stack([l1, l2], -1), ok, a, torch.stack([r1, r2], -1)
    r_S = r[:, S]
    lam, ok = _reduced_solve(P[:, S.unsqueeze(-1), S.unsqueeze(-2)], r_S)
    a = a0.unsqueeze(1) - (lam.unsqueeze(-1) * W[:, S]).sum(-2)
    return lam, ok, a, r_S


def _solve_chunk(H, F, G, h, tol):
    b, M, n = G.shape
    L, _ = torch.linalg.cholesky_ex(H)
    Hinv = torch.cholesky_inverse(L)
    a0 = -(Hinv @ F.unsqueeze(-1)).squeeze(-1)
    W = G @ Hinv
    P = W @ G.transpose(1, 2)
    r = (G @ a0.unsqueeze(-1)).squeeze(-1) - h
    obj0 = 0.5 * (F * a0).sum(-1)
    # rows scaled so that "feasible" reads (g·a - h) / scale <= tol for every row
    row_scale = 1.0 + h.abs() + G.abs().sum(-1) * (1.0 + a0.abs().amax(-1, keepdim=True))
    Gt_scaled = (G / row_scale.unsqueeze(-1)).transpose(1, 2)
    h_scaled = (h / row_scale).unsqueeze(1)
    inf = torch.full_like(obj0, torch.inf)

    feasible0 = (r / row_scale <= tol).all(-1)
    best_obj = torch.where(feasible0, obj0, inf)  # primal + dual feasible candidates
    best_primal = best_obj.clone()  # primal feasible only (fallback for degenerate cases)
    best = torch.zeros(b, 2, dtype=torch.long, device=G.device)  # (k, candidate) of best_obj
    best_p = best.clone()
    for k in range(1, min(n, M) + 1):
        lam, ok, a, r_S = _candidates(k, M, P, r, a0, W, G.device)
        viol = torch.baddbmm(-h_scaled, a, Gt_scaled).amax(-1)  # [b, C]
        primal = ok & (viol <= tol)
        dual = (lam >= -tol * (1.0 + lam.abs().amax(-1, keepdim=True))).all(-1)
        obj = obj0.unsqueeze(1) + 0.5 * (lam * r_S).sum(-1)
        for sel, cur_obj, cur_best in ((primal & dual, best_obj, best), (primal, best_primal, best_p)):
            cmin, cidx = torch.where(sel, obj, torch.inf).min(-1)
            better = cmin < cur_obj
            cur_obj.copy_(torch.where(better, cmin, cur_obj))
            cur_best[:, 0] = torch.where(better, k, cur_best[:, 0])
            cur_best[:, 1] = torch.where(better, cidx, cur_best[:, 1])
    use_primal = torch.isinf(best_obj) & torch.isfinite(best_primal)
    choice = torch.where(use_primal.unsqueeze(-1), best_p, best)
    feasible = torch.isfinite(best_obj) | torch.isfinite(best_primal)

    idx = torch.full((b, n), -1, dtype=torch.long, device=G.device)
    for k in range(1, min(n, M) + 1):
        sel = choice[:, 0] == k
        if sel.any():
            rows = subsets(M, k, G.device)[choice[sel, 1]]
            idx[sel] = torch.cat([rows, rows.new_full((rows.shape[0], n - k), -1)], 1)
    status = torch.where(
        feasible,
        torch.full_like(choice[:, 0], QPStatus.OPTIMAL),
        torch.full_like(choice[:, 0], QPStatus.INFEASIBLE),
    ).to(torch.int8)
    return idx, status


def solve_enumeration(H, F, G, h, tol: float = 1e-9):
    """Find the optimal active set of every problem by enumeration.

    Args:
        H ``[B,n,n]`` (PD, symmetric), F ``[B,n]``, G ``[B,M,n]``, h ``[B,M]``, all float64.
        tol: relative primal / dual feasibility tolerance.

    Returns:
        ``idx [B,n]`` (active rows, ``-1`` padded) and ``status [B]`` (int8 :class:`QPStatus`).
    """
    B, M, n = G.shape
    C = n_candidates(M, n)
    chunk = max(1, MAX_WORK_ELEMENTS // max(1, C * max(M, n)))
    outs = [
        _solve_chunk(H[i : i + chunk], F[i : i + chunk], G[i : i + chunk], h[i : i + chunk], tol)
        for i in range(0, B, chunk)
    ]
    return torch.cat([o[0] for o in outs]), torch.cat([o[1] for o in outs])
