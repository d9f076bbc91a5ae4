"""Exact QP solve for two variables (planar agents' CBF-QPs) by closed-form enumeration.

With ``n = 2`` an active set has at most two rows, so every quantity of the enumeration
(:mod:`~hmarl_cbf.qp.enumeration`: ``a₀ = −H⁻¹F``, ``W = ḠH⁻¹``, ``P = ḠH⁻¹Ḡᵀ``,
``r = Ḡa₀ − h̄``) and of every candidate has a closed form: a few elementwise operations on
contiguous ``[candidate, problem]`` tensors (the ``M`` single rows and the ``M(M−1)/2`` row
pairs), with no batched matrix products on 2 × 2 blocks and no gathers across strided
dimensions — on small matrices those cost more than the arithmetic.

1. *Dual screen* (float32, float 0/1 masks, see :mod:`.masks`; temporaries in
   :mod:`.scratch` memory, in chunks of bounded size): by weak duality the dual-feasible
   candidate (``λ_S ≥ 0``) of largest cost ``½F·a₀ + ½λ_S·r_S`` is the optimum, so no
   candidate is checked against the rows.
2. *Verify* the winner in float64 (:func:`kkt_point`): one row's projection of ``a₀``, or a
   pair's point and multipliers from its two rows by Cramer's rule; primal and dual
   feasibility.
3. *Farkas certificate* (:func:`_farkas`) for winners that fail: an infeasible problem's
   dual-max winner proves its infeasibility from its most violated row.
4. *Fallback* (:func:`_fallback`) for what is left (degenerate ties, mostly), float64: every
   candidate's point against every row; the first primal- and dual-feasible candidate wins
   (else the cheapest primal-feasible one); none primal feasible proves infeasibility.

The backward pass (:func:`planar_backward`) is the closed form of the KKT solve.
"""
from __future__ import annotations

from functools import lru_cache

import torch

from . import masks
from .kkt import SINGULAR_PIVOT, dual_feasible, scatter_rows
from .scratch import MAX_KEPT_ELEMENTS, scratch
from .status import QPStatus

#: Bound on the elements of one fallback chunk's ``[pairs, M, chunk]`` residual tensor
#: (counted as ``M³ × chunk``).
MAX_FALLBACK_ELEMENTS = 1 << 23


@lru_cache(maxsize=8)
def _adjugate_sign(dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """``adj(A)ᵀ = flip(A) ∘ sign`` for 2 × 2 blocks (``adj(A) = [[d, −b], [−c, a]]``)."""
    return torch.tensor([[1.0, -1.0], [-1.0, 1.0]], dtype=dtype, device=device)


def _adjugate_t(A):
    """``[B, 2, 2]`` transposed adjugates ``adj(A)ᵀ`` of ``A [B, 2, 2]`` (``A⁻ᵀ = adj(A)ᵀ / det A``;
    contiguous: elementwise ops on transposed views are several times slower on CPU)."""
    return A.flip(-1, -2) * _adjugate_sign(A.dtype, A.device)


def _det(A):
    """``[B]`` determinants of ``A [B, 2, 2]``."""
    return A[:, 0, 0] * A[:, 1, 1] - A[:, 0, 1] * A[:, 1, 0]


def matvec(A, v):
    """``A v`` for ``A [B, k, 2]``, ``v [B, 2]`` -> ``[B, k]`` (two multiply-adds: on CPU a
    ``bmm`` or a ``sum`` over a dimension of size 2 costs several times more)."""
    return torch.addcmul(A[..., 0] * v[:, 0:1], A[..., 1], v[:, 1:2])


def rmatvec(A, v):
    """``Aᵀ v`` for ``A [B, 2, 2]``, ``v [B, 2]`` -> ``[B, 2]``."""
    return torch.addcmul(A[:, 0] * v[:, 0:1], A[:, 1], v[:, 1:2])


def inverse(H):
    """``[B, 2, 2]`` inverses of positive-definite ``H [B, 2, 2]`` (closed form)."""
    return _adjugate_t(H).div_(_det(H).view(-1, 1, 1))  # symmetric: adj(H) = adj(H)ᵀ


def _row_products(Hinv, G0, G1):
    """Candidate-major rows ``W = GH⁻¹`` (``W0, W1 [M, B]``) and ``p = diag(GH⁻¹Gᵀ) [M, B]``
    from the columns ``G0, G1 [M, B]`` of ``G`` and ``Hinv [B, 2, 2]``."""
    a, b, d = Hinv[:, 0, 0], Hinv[:, 0, 1], Hinv[:, 1, 1]
    W0, W1 = torch.addcmul(a * G0, b, G1), torch.addcmul(b * G0, d, G1)
    return W0, W1, torch.addcmul(W0 * G0, W1, G1)


def kkt_point(H, Hinv, F, G, h, a0, idx):
    """Point and multipliers of the active rows ``idx [B, 2]`` (ascending, ``-1``: unused),
    float64, closed form; ``Hinv = H⁻¹``, ``a₀ = −H⁻¹F``.

    No row: ``a₀``. One row ``s``: ``a₀ − λ H⁻¹s`` with ``λ = (s·a₀ − h) / (sᵀH⁻¹s)``. Two rows:
    their intersection ``G_S x = h_S`` and ``G_Sᵀ λ = −(Hx + F)`` by Cramer's rule (exact to
    rounding however ill-conditioned ``H`` is, unlike ``a₀ − (H⁻¹G_Sᵀ)λ``).

    Returns ``x [B, 2]``, ``lam_S [B, 2]``, ``ok [B]`` (the set's system is nonsingular) and
    the set's rows ``(G_S [B,2,2], h_S [B,2], adj(G_S)ᵀ, 1/det(G_S) [B,1], det ≠ 0 [B])`` for
    :func:`_farkas`.
    """
    tiny = torch.finfo(G.dtype).tiny ** 0.5
    safe = idx.clamp(min=0)
    G_S = torch.gather(G, 1, safe.unsqueeze(-1).expand(-1, -1, 2))  # [B, 2, 2]
    h_S = torch.gather(h, 1, safe)
    single, pair = (idx >= 0).unbind(1)
    # one row
    s = G_S[:, 0]
    w = matvec(Hinv, s)  # H⁻¹s
    p = matvec(s.unsqueeze(1), w).squeeze(1)
    ok1 = p > tiny
    lam1 = (matvec(s.unsqueeze(1), a0).squeeze(1) - h_S[:, 0]) / p.clamp(min=tiny)
    x1 = a0 - lam1.unsqueeze(1) * w
    # two rows
    det = _det(G_S)
    ok2 = det != 0
    inv = torch.where(ok2, det, 1.0).reciprocal_().unsqueeze(1)
    adj_t = _adjugate_t(G_S)
    x2 = rmatvec(adj_t, h_S).mul_(inv)  # G_S⁻¹ h_S
    q = matvec(H, x2).add_(F)
    lam2 = matvec(adj_t, q).mul_(-inv)  # −G_S⁻ᵀ q
    x = torch.where(pair.unsqueeze(1), x2, torch.where(single.unsqueeze(1), x1, a0))
    lam_S = torch.where(pair.unsqueeze(1), lam2, torch.stack([lam1 * single, torch.zeros_like(lam1)], 1))
    return x, lam_S, torch.where(pair, ok2, ok1 | ~single), (G_S, h_S, adj_t, inv, ok2)


def _fallback(H, Hinv, F, G, h, a0, tol):
    """Exhaustive check of every candidate's point (float64, candidate-major ``[C, b]``).

    Points: ``a₀``; for each row its projection ``a₀ − λH⁻¹g``; for each pair of rows their
    intersection (Cramer), with multipliers ``G_Sᵀλ = −(Hx + F)``. Every point is checked
    against every row; of the primal- and dual-feasible candidates the first wins, else the
    cheapest primal-feasible one (``λ_S·r_S = 2(f(x_S) − f(a₀))``), and no primal-feasible
    candidate proves infeasibility (a nonempty feasible set contains a vertex, or a line on
    which some row is active).

    Returns ``idx [b, 2]``, ``x [b, 2]``, ``lam_S [b, 2]``, ``status [b]``.
    """
    b, M, _ = G.shape
    I, J, table = (t.to(G.device) for t in _pairs_cpu(M))
    tiny = torch.finfo(G.dtype).tiny ** 0.5
    G0, G1, hT = G[..., 0].t().contiguous(), G[..., 1].t().contiguous(), h.t().contiguous()  # [M, b]
    A0, A1 = a0[:, 0], a0[:, 1]
    # one row: w = H⁻¹g, λ = (g·a₀ − h) / (gᵀH⁻¹g)
    W0, W1, p = _row_products(Hinv, G0, G1)
    r = torch.addcmul(G0 * A0, G1, A1).sub_(hT)
    ok1 = p > tiny
    lam1 = r / p.clamp(min=tiny)
    # two rows: same singularity test as the screen, det(G_S H⁻¹ G_Sᵀ) > ε p_i p_j
    gi0, gi1, hi, pi, ri = (t.index_select(0, I) for t in (G0, G1, hT, p, r))
    gj0, gj1, hj, pj, rj = (t.index_select(0, J) for t in (G0, G1, hT, p, r))
    det = gi0 * gj1 - gi1 * gj0
    ok2 = det * det * _det(Hinv) > SINGULAR_PIVOT * pi * pj  # det(G_S H⁻¹ G_Sᵀ) = det(G_S)² det(H⁻¹)
    inv = 1.0 / torch.where(ok2, det, 1.0)
    X0, X1 = (gj1 * hi - gi1 * hj) * inv, (gi0 * hj - gj0 * hi) * inv
    q0 = torch.addcmul(H[:, 0, 0] * X0, H[:, 0, 1], X1).add_(F[:, 0])
    q1 = torch.addcmul(H[:, 0, 1] * X0, H[:, 1, 1], X1).add_(F[:, 1])
    li, lj = (gj0 * q1 - gj1 * q0) * inv, (gi1 * q0 - gi0 * q1) * inv
    # every candidate against every row
    Xa = torch.cat([A0.unsqueeze(0), A0 - lam1 * W0, X0])  # [C, b]
    Xb = torch.cat([A1.unsqueeze(0), A1 - lam1 * W1, X1])
    resid = scratch(Xa.shape[0] * M * b, G.dtype, G.device).view(Xa.shape[0], M, b)  # [C, M, b]
    torch.mul(G0, Xa.unsqueeze(1), out=resid).addcmul_(G1, Xb.unsqueeze(1)).sub_(hT)
    size = torch.maximum(Xa.abs(), Xb.abs()).add_(1.0).unsqueeze(1)
    scale = torch.addcmul(hT.abs().add_(1.0), G0.abs().add_(G1.abs()), size).mul_(tol)
    valid = torch.cat([torch.ones_like(ok1[:1]), ok1, ok2])
    primal = valid & (resid.sub_(scale).amax(1) <= 0)
    dual = torch.cat([torch.ones_like(ok1[:1]), lam1 >= -tol * (1.0 + lam1.abs()),
                      torch.minimum(li, lj) >= -tol * (1.0 + torch.maximum(li.abs(), lj.abs()))])
    cost = torch.cat([torch.zeros_like(r[:1]), lam1 * r, li * ri + lj * rj])
    best_kkt, pick_kkt = torch.where(primal & dual, cost, torch.inf).min(0)
    pick = torch.where(torch.isfinite(best_kkt), pick_kkt, torch.where(primal, cost, torch.inf).argmin(0))
    status = torch.where(primal.any(0), QPStatus.OPTIMAL, QPStatus.INFEASIBLE).to(torch.int8)
    at = pick.unsqueeze(0)
    x = torch.stack([Xa.gather(0, at)[0], Xb.gather(0, at)[0]], 1)
    lam_i = torch.cat([torch.zeros_like(r[:1]), lam1, li]).gather(0, at)[0]
    lam_j = torch.cat([r.new_zeros(1 + M, b), lj]).gather(0, at)[0]
    return table[pick], x, torch.stack([lam_i, lam_j], 1), status


def _farkas(G, h, idx, excess, rows, tol):
    """``[b]`` bool: an infeasibility certificate built from a failed winner.

    If the winner's rows ``S`` (``idx [b, 2]``; ``rows`` from :func:`kkt_point`; ``excess
    [b, M]`` of its point, see :func:`_row_excess`) are the dual-feasible set of largest dual
    value and the problem is infeasible, every violated row ``l`` is a nonpositive
    combination ``g_l = Σ r_s g_s`` of them (else one dual active-set step from ``S`` would
    reach a set of larger dual value). Then ``u = (1, −r) ≥ 0`` has ``Ḡᵀu = 0`` and
    ``h̄ᵀu = −(g_l·x − h_l) < 0``: Farkas' lemma. Checked for the most violated row, within
    ``tol``; a problem it does not certify goes to :func:`_fallback`.
    """
    l = excess.argmax(-1, keepdim=True)
    g_l, h_l = torch.gather(G, 1, l.unsqueeze(-1).expand(-1, -1, 2)).squeeze(1), torch.gather(h, 1, l).squeeze(1)
    G_S, h_S, adj_t, inv, nonsingular = rows
    single, pair = (idx >= 0).unbind(1)
    # two rows: G_Sᵀ r = g_l; one row s: r = g_l·s / s·s, valid when g_l ∥ s; none: g_l = 0
    r2 = torch.where(nonsingular.unsqueeze(1), matvec(adj_t, g_l).mul_(inv), torch.nan)  # G_Sᵀ r = g_l
    s = G_S[:, 0]
    r1 = matvec(s.unsqueeze(1), g_l).squeeze(1) / matvec(s.unsqueeze(1), s).squeeze(1)
    parallel = (g_l - r1.unsqueeze(1) * s).abs().amax(-1) <= tol * g_l.abs().amax(-1)
    r1 = torch.where(parallel, r1, torch.nan)
    r = torch.where(pair.unsqueeze(1), r2, torch.stack([torch.where(single, r1, 0.0), torch.zeros_like(r1)], 1))
    rows_or_zero = single | (g_l.abs().amax(-1) == 0)  # no active row: only a violated zero row certifies
    nonpositive = r.amax(-1) <= tol * (1.0 + r.abs().amax(-1))  # NaN (singular, not parallel) fails
    rh = r.clamp(max=0.0) * h_S
    value = h_l - rh[:, 0] - rh[:, 1]
    return rows_or_zero & nonpositive & (value < -tol * (1.0 + h_l.abs() + rh.abs().amax(-1)))


@lru_cache(maxsize=32)
def _pairs_cpu(M: int):
    """Row pairs ``i < j`` as index vectors ``(I, J)`` and the candidate table ``[1 + M + M(M−1)/2, 2]``
    (rows of the empty set, the singles, the pairs; ``-1`` unused)."""
    I, J = torch.triu_indices(M, M, 1)
    table = torch.cat([torch.full((1, 2), -1), torch.stack([torch.arange(M), torch.full((M,), -1)], 1),
                       torch.stack([I, J], 1)])
    return I, J, table


#: The screen's singular-pair threshold on ``det P_SS / (p_i p_j) = sin²∠(g_i, g_j)`` (H-metric):
#: float32 rounding leaves ≈ 1e-7 for parallel rows, so pairs within ≈ 0.2° of parallel are
#: left to the float64 fallback.
SCREEN_PIVOT = 64 * torch.finfo(torch.float32).eps

#: Added to the cost of screened-out candidates (finite: the masks are float, see :mod:`.masks`);
#: costs are clamped to ±1e29, so a screened-out candidate never beats the empty set's 0.
EXCLUDED = -1e30


@lru_cache(maxsize=32)
def _first_weights(C: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """``[C, 1]`` weights ``C − i`` of :func:`_first_max`."""
    return C - torch.arange(C, dtype=dtype, device=device).unsqueeze(1)


def _first_max(cost, out):
    """Index ``[B]`` of the first maximum along dim 0 of ``cost [C, B]`` (``argmax`` and bool
    masks are several times slower than this float arithmetic on CPU); ``out``: scratch
    ``[C, B]``."""
    C = cost.shape[0]
    at_max = torch.ge(cost, cost.amax(0, keepdim=True), out=out).mul_(_first_weights(C, cost.dtype, cost.device))
    return (C - at_max.amax(0)).long()


def _dual_screen(Hinv, G, r, tol):
    """Rows ``idx [B, 2]`` of the dual-feasible candidate of largest cost per problem.

    Computed in float32 with float masks (the caller recomputes and verifies the winner in
    float64), in candidate-major layout: contiguous ``[candidates, B]`` tensors, so selecting
    the rows of the pairs is a contiguous copy. The pairs' temporaries live in
    :func:`~hmarl_cbf.qp.scratch.scratch` memory."""
    Hinv, G, r, tol = Hinv.float(), G.float(), r.float(), max(tol, 1e-6)
    B, M = G.shape[:2]
    I, J, table = (t.to(G.device) for t in _pairs_cpu(M))
    C2, C = I.numel(), 1 + M + I.numel()
    tiny = torch.finfo(G.dtype).tiny ** 0.5
    G0, G1 = G[..., 0].t().contiguous(), G[..., 1].t().contiguous()  # [M, B]
    W0, W1, p = _row_products(Hinv, G0, G1)
    rT = r.t().contiguous()
    work = scratch((8 * C2 + C) * B, G.dtype, G.device)
    pi, pj, ri, rj, pij, t5, t6, ok2 = work[: 8 * C2 * B].view(8, C2, B).unbind(0)
    cost = work[8 * C2 * B :].view(C, B)  # 2 × dual cost − Fᵀa₀ per candidate: ∅, rows, pairs
    # single rows
    lam1 = rT / p.clamp(min=tiny)
    dual1 = masks.gt(p, tiny).mul_(masks.ge(lam1, -tol * (1.0 + lam1.abs())))
    cost[0].zero_()
    torch.add(lam1.mul_(rT).clamp_(-1e29, 1e29), dual1.sub_(1.0).mul_(-EXCLUDED), out=cost[1 : 1 + M])
    # pairs: P_SS λ = r_S by Cramer's rule
    torch.index_select(p, 0, I, out=pi)
    torch.index_select(p, 0, J, out=pj)
    torch.index_select(rT, 0, I, out=ri)
    torch.index_select(rT, 0, J, out=rj)
    torch.index_select(W0, 0, I, out=pij).mul_(torch.index_select(G0, 0, J, out=t5))
    pij.addcmul_(torch.index_select(W1, 0, I, out=t5), torch.index_select(G1, 0, J, out=t6))
    floor = torch.mul(pi, pj, out=t5)
    det = torch.addcmul(floor, pij, pij, value=-1.0, out=t6)
    torch.gt(det, floor.mul_(SCREEN_PIVOT), out=ok2)  # nonsingular (zero rows: 0 > 0 fails)
    inv = torch.maximum(det, floor, out=t5).clamp_(min=tiny).reciprocal_()
    li = torch.mul(pj, ri, out=t6).addcmul_(pij, rj, value=-1.0).mul_(inv)
    lj = pi.mul_(rj).addcmul_(pij, ri, value=-1.0).mul_(inv)
    # min(λ) ≥ −tol (1 + max(λ)): the relative dual test of the float64 check (both negative: fails)
    slack = torch.minimum(li, lj, out=pij).add_(torch.maximum(li, lj, out=pj), alpha=tol)
    dual2 = torch.ge(slack, -tol, out=t5).mul_(ok2)
    cost2 = torch.mul(li, ri, out=cost[1 + M :]).addcmul_(lj, rj).clamp_(-1e29, 1e29)
    cost2.add_(dual2.sub_(1.0).mul_(-EXCLUDED))  # screened out: ≤ EXCLUDED + 1e29, below the empty set's 0
    return table[_first_max(cost, work[: C * B].view(C, B) if C <= 8 * C2 else torch.empty_like(cost))]


def solve_planar(H, F, G, h, tol: float = 1e-9, Hinv=None):
    """Optimal active set and KKT point of every two-variable problem (module docstring).

    Args:
        H ``[B,2,2]`` (PD, symmetric), F ``[B,2]``, G ``[B,M,2]``, h ``[B,M]``, float64.
        tol: relative primal / dual feasibility tolerance.
        Hinv: ``H⁻¹`` when the caller has it (e.g. to keep it for :func:`planar_backward`).

    Returns:
        ``idx [B,2]`` (active rows, ascending, ``-1`` padded), ``status [B]`` (int8
        :class:`QPStatus`), ``x [B,2]``, ``lam [B,M]`` and ``ok [B]`` (nonsingular system).
    """
    B, M, _ = G.shape
    Hinv = inverse(H) if Hinv is None else Hinv
    a0 = -matvec(Hinv, F)
    r = matvec(G, a0).sub_(h)
    # the screen's scratch memory holds ≈ 9 [pairs, B] tensors: chunks keep it bounded
    chunk = max(1, MAX_KEPT_ELEMENTS // (9 * (1 + M + M * (M - 1) // 2)))
    if B <= chunk:
        idx = _dual_screen(Hinv, G, r, tol)
    else:
        idx = torch.cat([_dual_screen(Hinv[i : i + chunk], G[i : i + chunk], r[i : i + chunk], tol)
                         for i in range(0, B, chunk)])
    x, lam_S, ok, rows = kkt_point(H, Hinv, F, G, h, a0, idx)
    excess = _row_excess(G, h, x, tol)
    good = ok & (excess.amax(-1) <= 0) & dual_feasible(lam_S, tol)
    status = torch.full((B,), QPStatus.OPTIMAL, dtype=torch.int8, device=G.device)
    if not good.all():
        # on every problem: cheaper than selecting the few that need it
        proven = ~good & _farkas(G, h, idx, excess, rows, tol)
        status = torch.where(proven, QPStatus.INFEASIBLE, status)
        rest = (~good & ~proven).nonzero().squeeze(-1)
        if rest.numel():
            chunk = max(1, MAX_FALLBACK_ELEMENTS // max(1, M ** 3))
            outs = [_fallback(H[c], Hinv[c], F[c], G[c], h[c], a0[c], tol) for c in rest.split(chunk)]
            idx[rest], x[rest], lam_S[rest], status[rest] = (torch.cat([o[k] for o in outs]) for k in range(4))
        # unsolved problems: the unconstrained minimiser, no active rows
        unsolved = (status != QPStatus.OPTIMAL).unsqueeze(1)
        x = torch.where(unsolved, a0, x)
        idx = torch.where(unsolved, -1, idx)
        lam_S = torch.where(unsolved, 0.0, lam_S)
    ok = torch.ones(B, dtype=torch.bool, device=G.device)  # every chosen set is nonsingular by construction
    return idx, status, x, scatter_rows(lam_S, idx, M), ok


def _row_excess(G, h, x, tol):
    """``[B, M]`` residual of each row at ``x [B, 2]`` beyond ``tol`` × its
    :func:`~hmarl_cbf.qp.kkt.row_scale` (``≤ 0``: the row holds; written out for two
    variables: a reduction over a size-2 dimension is slow on CPU)."""
    absG = G.abs()
    scale = torch.addcmul(h.abs().add_(1.0), absG[..., 0].add(absG[..., 1]), x.abs().amax(-1, keepdim=True).add_(1.0))
    return matvec(G, x).sub_(h).sub_(scale.mul_(tol))


def planar_backward(Hinv, G, x, lam, idx, grad_x, solved):
    """Closed-form implicit gradients of two-variable problems (same results as
    :func:`~hmarl_cbf.qp.kkt.kkt_backward`, which solves the padded 4 × 4 KKT system).

    ``K [dx; dy] = [−g; 0]`` per active set: no row ``dx = −H⁻¹g``; one row ``s``:
    ``dy = −(sᵀH⁻¹g) / (sᵀH⁻¹s)``, ``dx = −H⁻¹(g + dy s)``; two rows: ``dx = 0``,
    ``G_Sᵀ dy = −g`` (Cramer). Shapes: Hinv = H⁻¹ ``[B,2,2]``, G ``[B,M,2]``, x ``[B,2]``, lam ``[B,M]``,
    idx ``[B,2]`` (``-1``: unused), grad_x ``[B,2]``, solved ``[B]`` (others get zeros).
    Returns ``(∂L/∂H, ∂L/∂F, ∂L/∂G, ∂L/∂h)``.
    """
    B, M, _ = G.shape
    safe = idx.clamp(min=0)
    G_S = torch.gather(G, 1, safe.unsqueeze(-1).expand(-1, -1, 2))  # [B, 2, 2]
    single, pair = (idx >= 0).unbind(1)
    u = matvec(Hinv, grad_x)  # H⁻¹g
    s = G_S[:, 0]
    w = matvec(Hinv, s)  # H⁻¹s
    p = matvec(s.unsqueeze(1), w).squeeze(1)
    dy1 = matvec(s.unsqueeze(1), u).squeeze(1).div_(torch.where(single, p, 1.0)).neg_() * single
    dx1 = torch.addcmul(u, dy1.unsqueeze(1), w).neg_()
    det = _det(G_S)
    inv = torch.where(pair & (det != 0), det, 1.0).reciprocal_().unsqueeze(1)
    dy2 = matvec(_adjugate_t(G_S), grad_x).mul_(-inv)  # −G_S⁻ᵀ g
    keep = solved.unsqueeze(1)
    dx = torch.where(pair.unsqueeze(1), 0.0, dx1) * keep
    dy_S = torch.where(pair.unsqueeze(1), dy2, torch.stack([dy1, torch.zeros_like(dy1)], 1)) * keep
    # outer products as 2 × 2 matrix products (broadcast products of [B,2,1] and [B,1,2] are slow)
    rows = torch.stack([dx, x], 1)  # [B, 2, 2]: rows dxᵀ, xᵀ
    grad_H = torch.bmm(torch.stack([x, dx], 2), rows).mul_(0.5)  # ½(x dxᵀ + dx xᵀ)
    # λ dxᵀ + dy xᵀ is zero off the active rows: formed on the [B, 2] slots, then scattered
    lam_S = torch.gather(lam, 1, safe) * single.unsqueeze(1)  # single: any row used (padding last)
    lam_S[:, 1] *= pair
    grad_G_S = torch.bmm(torch.stack([lam_S, dy_S], 2), rows)
    grad_G = G.new_zeros(B, M, 2).scatter_add_(1, safe.unsqueeze(-1).expand(-1, -1, 2), grad_G_S)
    return grad_H, dx, grad_G, scatter_rows(dy_S.neg_(), idx, M)
