"""Exact QP solve for two variables (planar agents' CBF-QPs) by closed-form enumeration.

With ``n = 2`` an active set has at most two rows, so every quantity of the enumeration
(:mod:`~hmarl_cbf.qp.enumeration`: ``a₀ = −H⁻¹F``, ``W = ḠH⁻¹``, ``P = ḠH⁻¹Ḡᵀ``,
``r = Ḡa₀ − h̄``) and of every candidate has a closed form: a few elementwise operations on
contiguous ``[candidate, problem]`` tensors (the ``M`` single rows and the ``M(M−1)/2`` row
pairs), with no batched matrix products on 2 × 2 blocks and no gathers across strided
dimensions — on small matrices those cost more than the arithmetic.

1. *Dual screen* (float32, float 0/1 masks, see :mod:`.masks`): by weak duality the
   dual-feasible candidate (``λ_S ≥ 0``) of largest cost ``½F·a₀ + ½λ_S·r_S`` is the optimum,
   so no candidate is checked against the rows.
2. *Verify* the winner in float64: its multipliers from the reduced system (a pair's point and
   multipliers from its two rows by Cramer's rule), primal and dual feasibility.
3. *Fallback* for the problems that fail (infeasible ones, degenerate ties), float64: the
   residual of row ``l`` at a candidate's point is ``r_l − Σ_{s∈S} λ_s P_sl`` (no points
   needed), so every candidate is checked against every row; the cheapest primal- and
   dual-feasible one wins (else the cheapest primal-feasible one); none primal feasible
   proves infeasibility.
"""
from __future__ import annotations

from functools import lru_cache

import torch

from . import masks
from .kkt import SINGULAR_PIVOT, dual_feasible, row_scale, scatter_rows
from .status import QPStatus

#: Bound on the elements of one fallback chunk's ``[pairs, M, chunk]`` residual tensor
#: (counted as ``M³ × chunk``).
MAX_FALLBACK_ELEMENTS = 1 << 23


def _factor_points(H, F, G):
    """Closed-form ``a₀ = −H⁻¹F [B,2]`` and ``W = GH⁻¹ [B,M,2]``."""
    a, b, d = H[:, 0, 0:1], H[:, 0, 1:2], H[:, 1, 1:2]  # [B, 1]
    inv_det = 1.0 / (a * d - b * b)
    F0, F1 = F[:, 0:1], F[:, 1:2]
    a0 = torch.cat([(b * F1 - d * F0) * inv_det, (b * F0 - a * F1) * inv_det], 1)
    G0, G1 = G[..., 0], G[..., 1]  # [B, M]
    return a0, torch.stack([(d * G0 - b * G1) * inv_det, (a * G1 - b * G0) * inv_det], -1)


def _point(a0, W, lam_S, idx):
    """The point ``a₀ − Σ_s λ_s W_s [B, 2]`` of active rows ``idx [B, 2]`` (``-1``: unused, ``λ = 0``)."""
    W_S = torch.gather(W, 1, idx.clamp(min=0).unsqueeze(-1).expand(-1, -1, 2))  # [B, 2, 2]
    return a0 - (lam_S.unsqueeze(-1) * W_S).sum(1)


def _vertices(H, F, G, h, idx, x, lam_S):
    """Where two rows are active, the point is their intersection ``G_S x = h_S`` and the
    multipliers solve ``G_Sᵀ λ = −(Hx + F)`` (2 × 2 Cramer's rule: exact to rounding however
    ill-conditioned ``H`` is, unlike ``a₀ − W_Sᵀλ``); other problems keep ``x``, ``lam_S``."""
    pair = idx[:, 1] >= 0
    if not pair.any():
        return x, lam_S
    safe = idx.clamp(min=0)
    G_S = torch.gather(G, 1, safe.unsqueeze(-1).expand(-1, -1, 2))  # [B, 2, 2]
    h_S = torch.gather(h, 1, safe)
    a, b, c, d = G_S[:, 0, 0], G_S[:, 0, 1], G_S[:, 1, 0], G_S[:, 1, 1]
    det = a * d - b * c
    inv = 1.0 / torch.where(pair & (det != 0), det, torch.ones_like(det))
    xv = torch.stack([(d * h_S[:, 0] - b * h_S[:, 1]) * inv, (a * h_S[:, 1] - c * h_S[:, 0]) * inv], 1)
    g = (H * xv.unsqueeze(1)).sum(-1) + F
    lv = torch.stack([(c * g[:, 1] - d * g[:, 0]) * inv, (b * g[:, 0] - a * g[:, 1]) * inv], 1)
    keep = pair.unsqueeze(1)
    return torch.where(keep, xv, x), torch.where(keep, lv, lam_S)


def _fallback(H, F, G, h, tol):
    """Exhaustive primal + dual check of every candidate (float64, candidate-major layout):
    ``(idx [b, 2], lam_S [b, 2], status [b])``. The residual of row ``l`` at a candidate's
    point is ``r_l − Σ_{s∈S} λ_s P_sl``, so no points are formed."""
    b, M, _ = G.shape
    I, J, table = (t.to(G.device) for t in _pairs_cpu(M))
    tiny = torch.finfo(G.dtype).tiny ** 0.5
    a0, W = _factor_points(H, F, G)
    r = (G[..., 0] * a0[:, 0:1] + G[..., 1] * a0[:, 1:2] - h).t().contiguous()  # [M, b]
    W0, W1 = W[..., 0].t().contiguous(), W[..., 1].t().contiguous()
    G0, G1 = G[..., 0].t().contiguous(), G[..., 1].t().contiguous()
    P = W0.unsqueeze(1) * G0.unsqueeze(0) + W1.unsqueeze(1) * G1.unsqueeze(0)  # [M, M, b]
    slack = (tol * row_scale(G, h, a0)).t() - r  # [M, b]: row l holds at a point iff shift_l ≤ slack_l
    p = P.diagonal(dim1=0, dim2=1).t()  # [M, b]
    ok1 = p > tiny
    lam1 = r / p.clamp(min=tiny)
    P_I, P_J = P.index_select(0, I), P.index_select(0, J)  # [C2, M, b]
    pi, pj, pij, ri, rj = p[I], p[J], P_I.gather(1, J.view(-1, 1, 1).expand(-1, 1, b)).squeeze(1), r[I], r[J]
    det = pi * pj - pij * pij
    ok2 = ok1[I] & ok1[J] & (det > SINGULAR_PIVOT * pi * pj)
    inv = 1.0 / torch.where(ok2, det, torch.ones_like(det))
    li, lj = (pj * ri - pij * rj) * inv, (pi * rj - pij * ri) * inv
    primal0 = (slack >= 0).all(0)
    primal1 = ok1 & ((-lam1.unsqueeze(1) * P - slack).amax(1) <= 0)
    primal2 = ok2 & ((-li.unsqueeze(1) * P_I - lj.unsqueeze(1) * P_J - slack).amax(1) <= 0)
    dual1 = lam1 >= -tol * (1.0 + lam1.abs())
    dual2 = torch.minimum(li, lj) >= -tol * (1.0 + torch.maximum(li.abs(), lj.abs()))
    cost = torch.cat([torch.zeros_like(r[:1]), lam1 * r, li * ri + lj * rj])  # [C, b]
    primal = torch.cat([primal0.unsqueeze(0), primal1, primal2])
    kkt = primal & torch.cat([torch.ones_like(primal0).unsqueeze(0), dual1, dual2])
    inf = torch.full_like(cost, torch.inf)
    best_kkt, pick_kkt = torch.where(kkt, cost, inf).min(0)
    pick = torch.where(torch.isfinite(best_kkt), pick_kkt, torch.where(primal, cost, inf).argmin(0))
    status = torch.where(primal.any(0), QPStatus.OPTIMAL, QPStatus.INFEASIBLE).to(torch.int8)
    lam_i = torch.cat([torch.zeros_like(r[:1]), lam1, li]).gather(0, pick.unsqueeze(0)).squeeze(0)
    lam_j = torch.cat([r.new_zeros(1 + M, b), lj]).gather(0, pick.unsqueeze(0)).squeeze(0)
    return table[pick], torch.stack([lam_i, lam_j], 1), status


@lru_cache(maxsize=32)
def _pairs_cpu(M: int):
    """Row pairs ``i < j`` as index vectors ``(I, J)`` and the candidate table ``[1 + M + M(M−1)/2, 2]``
    (rows of the empty set, the singles, the pairs; ``-1`` unused)."""
    I, J = torch.triu_indices(M, M, 1)
    table = torch.cat([torch.full((1, 2), -1), torch.stack([torch.arange(M), torch.full((M,), -1)], 1),
                       torch.stack([I, J], 1)])
    return I, J, table


#: Cost given to screened-out candidates (finite: the masks are float, see :mod:`.masks`).
EXCLUDED = -1e30


def _first_max(cost):
    """Index ``[B]`` of the first maximum along dim 0 of ``cost [C, B]`` (``argmax`` and bool
    masks are several times slower than this float arithmetic on CPU)."""
    C = cost.shape[0]
    ar = torch.arange(C, dtype=cost.dtype, device=cost.device).unsqueeze(1)
    at_max = masks.ge(cost, cost.amax(0, keepdim=True))
    return (C - at_max * (C - ar)).amin(0).long()


def _dual_screen(H, G, r, tol):
    """Rows ``idx [B, 2]`` of the dual-feasible candidate of largest cost per problem.

    Computed in float32 with float masks (the caller recomputes and verifies the winner in
    float64), in candidate-major layout: contiguous ``[candidates, B]`` tensors, so selecting
    the rows of the pairs is a contiguous copy."""
    H, G, r, tol = H.float(), G.float(), r.float(), max(tol, 1e-6)
    M = G.shape[1]
    I, J, table = (t.to(G.device) for t in _pairs_cpu(M))
    tiny = torch.finfo(G.dtype).tiny ** 0.5
    a, b, d = H[:, 0, 0], H[:, 0, 1], H[:, 1, 1]  # [B]
    inv_det = 1.0 / (a * d - b * b)
    G0, G1 = G[..., 0].t().contiguous(), G[..., 1].t().contiguous()  # [M, B]
    W0, W1 = (d * G0 - b * G1) * inv_det, (a * G1 - b * G0) * inv_det  # rows of G H⁻¹
    rT = r.t().contiguous()
    p = W0 * G0 + W1 * G1  # diag(P)
    ok1 = masks.gt(p, tiny)
    lam1 = rT / p.clamp(min=tiny)
    dual1 = ok1 * masks.ge(lam1, -tol * (1.0 + lam1.abs()))
    # pairs, in place where possible (fresh allocations dominate the cost of mid-size ops)
    pi, pj, ri, rj = p.index_select(0, I), p.index_select(0, J), rT.index_select(0, I), rT.index_select(0, J)
    pij = W0.index_select(0, I).mul_(G0.index_select(0, J)).addcmul_(W1.index_select(0, I), G1.index_select(0, J))
    floor = pi * pj
    det = torch.addcmul(floor, pij, pij, value=-1.0)
    floor.mul_(SINGULAR_PIVOT)
    ok2 = masks.gt(det, floor).mul_(ok1.index_select(0, I)).mul_(ok1.index_select(0, J))
    inv = torch.maximum(det, floor).clamp_(min=tiny).reciprocal_()
    li = torch.addcmul(pj * ri, pij, rj, value=-1.0).mul_(inv)
    lj = torch.addcmul(pi.mul_(rj), pij, ri, value=-1.0).mul_(inv)
    bound = torch.maximum(li.abs(), lj.abs()).add_(1.0).mul_(-tol)
    dual2 = masks.ge(torch.minimum(li, lj), bound).mul_(ok2)
    cost2 = li.mul_(ri).addcmul_(lj, rj).clamp_(-1e29, 1e29)
    cost1 = (lam1 * rT).clamp_(-1e29, 1e29)
    cost = torch.cat([torch.zeros_like(rT[:1]), masks.select(dual1, cost1, EXCLUDED),
                      masks.select(dual2, cost2, EXCLUDED)])  # 2 × cost − Fᵀa₀
    return table[_first_max(cost)]


def _multipliers(W, G, r, idx):
    """float64 multipliers ``[B, 2]`` of the active rows ``idx [B, 2]`` (``-1``: unused) from
    their reduced system ``P_SS λ_S = r_S`` (closed form), and whether it is nonsingular."""
    tiny = torch.finfo(G.dtype).tiny ** 0.5
    safe = idx.clamp(min=0)
    W_S = torch.gather(W, 1, safe.unsqueeze(-1).expand(-1, -1, 2))  # [B, 2, 2]
    G_S = torch.gather(G, 1, safe.unsqueeze(-1).expand(-1, -1, 2))
    r_S = torch.gather(r, 1, safe)
    used = idx >= 0
    pii, pjj = (W_S[:, 0] * G_S[:, 0]).sum(-1), (W_S[:, 1] * G_S[:, 1]).sum(-1)
    pij = (W_S[:, 0] * G_S[:, 1]).sum(-1)
    ri, rj = r_S[:, 0], r_S[:, 1]
    pair = used[:, 1]
    det = torch.where(pair, pii * pjj - pij * pij, pii)  # a single row: its 1 × 1 system
    ok = ~used[:, 0] | ((pii > tiny) & (~pair | ((pjj > tiny) & (det > SINGULAR_PIVOT * pii * pjj))))
    inv = 1.0 / torch.where(ok & used[:, 0], det, torch.ones_like(det))
    lam_i = torch.where(pair, pjj * ri - pij * rj, ri) * inv
    lam_j = (pii * rj - pij * ri) * inv
    lam_S = torch.stack([lam_i, lam_j], 1) * (used & ok.unsqueeze(1))
    return lam_S, ok


def solve_planar(H, F, G, h, tol: float = 1e-9):
    """Optimal active set and KKT point of every two-variable problem (module docstring).

    Args:
        H ``[B,2,2]`` (PD, symmetric), F ``[B,2]``, G ``[B,M,2]``, h ``[B,M]``, float64.
        tol: relative primal / dual feasibility tolerance.

    Returns:
        ``idx [B,2]`` (active rows, ascending, ``-1`` padded), ``status [B]`` (int8
        :class:`QPStatus`), ``x [B,2]``, ``lam [B,M]`` and ``ok [B]`` (nonsingular system).
    """
    B, M, _ = G.shape
    a0, W = _factor_points(H, F, G)
    r = G[..., 0] * a0[:, 0:1] + G[..., 1] * a0[:, 1:2] - h
    idx = _dual_screen(H, G, r, tol)
    lam_S, ok = _multipliers(W, G, r, idx)
    x, lam_S = _vertices(H, F, G, h, idx, _point(a0, W, lam_S, idx), lam_S)
    resid = G[..., 0] * x[:, 0:1] + G[..., 1] * x[:, 1:2] - h
    good = ok & (resid <= tol * row_scale(G, h, x)).all(-1) & dual_feasible(lam_S, tol)
    status = torch.full((B,), QPStatus.OPTIMAL, dtype=torch.int8, device=G.device)
    if not good.all():
        rest = (~good).nonzero().squeeze(-1)
        chunk = max(1, MAX_FALLBACK_ELEMENTS // max(1, M ** 3))
        outs = [_fallback(H[c], F[c], G[c], h[c], tol) for c in rest.split(chunk)]
        idx = idx.index_put((rest,), torch.cat([o[0] for o in outs]))
        lam_S = lam_S.index_put((rest,), torch.cat([o[1] for o in outs]))
        status = status.index_put((rest,), torch.cat([o[2] for o in outs]))
        x_r, lam_r = _vertices(H[rest], F[rest], G[rest], h[rest], idx[rest],
                               _point(a0[rest], W[rest], lam_S[rest], idx[rest]), lam_S[rest])
        x, lam_S = x.index_put((rest,), x_r), lam_S.index_put((rest,), lam_r)
    ok = torch.ones(B, dtype=torch.bool, device=G.device)  # every chosen set is nonsingular by construction
    return idx, status, x, scatter_rows(lam_S, idx, M), ok
