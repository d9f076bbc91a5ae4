"""Exact batched QP solve by enumerating active sets (small ``n``).

The optimum of a strictly convex QP with ``n`` variables is the KKT point of some
linearly independent active set of at most ``n`` rows. For a candidate set ``S`` (a subset
of size ``0..n`` of the ``M`` stacked rows) the reduced system ``P_SS λ_S = r_S``, with
``P = Ḡ H⁻¹ Ḡᵀ``, ``r = Ḡ a₀ − h̄`` and ``a₀ = −H⁻¹F``, gives its multipliers, its point
``a = a₀ − H⁻¹ G_Sᵀ λ_S`` and its cost ``½F·a₀ + ½ λ_S·r_S``.

1. *Screens*: small batches (one env's agents) of 4–6 variables check every candidate at once
   in one padded batched solve (:func:`_dense_choice`, float64); the others screen in float32: first the
   empty set and the single rows, accepted when their KKT
   point is primal and dual feasible (most CBF-QPs: few rows bind); for the rest, by weak
   duality every dual-feasible candidate (``λ_S ≥ 0``) costs at most the optimum and the
   optimal set is one of them, so the dual-feasible candidate of largest cost is the answer —
   found without checking any candidate against all rows.
2. *Verify* (float64): the KKT point of the winner must be primal and dual feasible.
3. *Fallback* for the problems that fail: if no candidate point is primal feasible the
   problem is infeasible (a proof); the rest (degenerate ties) get the exhaustive check of
   every candidate. Everything is vectorised over (problem, candidate) and chunked in the
   batch to bound memory. Exact to rounding in float64.
"""

from __future__ import annotations

import itertools
from functools import lru_cache
from math import comb

import torch

from .kkt import SINGULAR_PIVOT, dual_feasible, row_scale, solve_equality_qp
from .planar import solve_planar
from .status import QPStatus

#: Largest number of elements of one [chunk, candidates, rows] work tensor.
MAX_WORK_ELEMENTS = 1 << 24
#: Batches with at most this many (problem, candidate) pairs take the one-shot dense screen
#: (:func:`_dense_choice`): every candidate of every size in one padded batched solve — few
#: tensor operations, which is what small batches (one env's agents per step) are bound by.
DENSE_MAX_PAIRS = 1 << 16
#: ... for this many variables: from 4 (below, the closed-form 2 × 2 / 3 × 3 screens are
#: faster, measured on the LiDAR suite's n = 3 QPs) to 6 (its factorisation is unrolled).
DENSE_MIN_VARIABLES, DENSE_MAX_VARIABLES = 4, 6


def n_candidates(n_rows: int, n: int) -> int:
    """Number of active sets of size ``0..n`` among ``n_rows`` rows."""
    return sum(comb(n_rows, k) for k in range(min(n, n_rows) + 1))


@lru_cache(maxsize=64)
def _subsets_cpu(n_rows: int, k: int) -> torch.Tensor:
    return torch.tensor(list(itertools.combinations(range(n_rows), k)), dtype=torch.long)


@lru_cache(maxsize=256)
def _structural_subsets_cpu(supports: tuple[int, ...], k: int) -> torch.Tensor:
    keep = [c for c in itertools.combinations(range(len(supports)), k)
            if bin(_union(supports, c)).count("1") >= k]
    return torch.tensor(keep, dtype=torch.long).reshape(len(keep), k)


def _union(supports, rows) -> int:
    u = 0
    for i in rows:
        u |= supports[i]
    return u


def row_supports(G: torch.Tensor) -> tuple[int, ...]:
    """Per row of ``G [B, M, n]``, the bitmask of the columns it touches in any problem."""
    nz = (G != 0).any(0)  # [M, n]
    weights = 1 << torch.arange(G.shape[-1], device=G.device)
    return tuple((nz.long() * weights).sum(-1).tolist())


def subsets(n_rows: int, k: int, device: torch.device, supports: tuple[int, ...] | None = None) -> torch.Tensor:
    """The ``k``-subsets of ``range(n_rows)`` as ``[C, k]`` long tensor on ``device``.

    With ``supports`` (:func:`row_supports`), subsets whose rows touch fewer than ``k``
    columns in every problem are left out: their reduced system is singular by structure
    (e.g. two bounds of one variable, or three rows that do not involve a CLF slack).
    """
    if supports is None or k == 1:
        return _subsets_cpu(n_rows, k).to(device)
    return _structural_subsets_cpu(supports, k).to(device)


def n_structural_candidates(supports: tuple[int, ...], n: int) -> int:
    """:func:`n_candidates` without the structurally singular sets."""
    return 1 + sum(len(subsets(len(supports), k, torch.device("cpu"), supports))
                   for k in range(1, min(n, len(supports)) + 1))


def _solve_2x2(a, b, d, r1, r2, tiny: float):
    """``[[a, b], [b, d]] λ = [r1, r2]`` elementwise: ``(λ1, λ2, ok)``; ``ok`` False if singular."""
    det = a * d - b * b
    ok = (a > tiny) & (d > tiny) & (det > SINGULAR_PIVOT * a * d)
    inv_det = 1.0 / torch.where(ok, det, torch.ones_like(det))
    return (d * r1 - b * r2) * inv_det, (a * r2 - b * r1) * inv_det, ok


def sym3_cofactors(a, b, c, d, e, f):
    """Cofactors ``(A00, A01, A02, A11, A12, A22)`` and determinant of the symmetric
    ``[[a,b,c],[b,d,e],[c,e,f]]`` (elementwise: cheaper than batched LAPACK on 3 × 3 blocks)."""
    A00, A01, A02 = d * f - e * e, c * e - b * f, b * e - c * d
    A11, A12, A22 = a * f - c * c, b * c - a * e, a * d - b * b
    return (A00, A01, A02, A11, A12, A22), a * A00 + b * A01 + c * A02


def is_diagonal(H: torch.Tensor) -> bool:
    """Every matrix of the batch ``[..., n, n]`` is diagonal."""
    return not bool((H - torch.diag_embed(H.diagonal(dim1=-2, dim2=-1))).any())


def _solve_3x3(a, b, c, d, e, f, r_S):
    """Symmetric ``[[a,b,c],[b,d,e],[c,e,f]] λ = r_S`` by Cramer's rule: ``(λ [..., 3], ok)``."""
    tiny = torch.finfo(a.dtype).tiny ** 0.5
    (A00, A01, A02, A11, A12, A22), det = sym3_cofactors(a, b, c, d, e, f)
    ok = (a > tiny) & (d > tiny) & (f > tiny) & (det > SINGULAR_PIVOT * a * d * f)
    inv = 1.0 / torch.where(ok, det, torch.ones_like(det))
    r0, r1, r2 = r_S[..., 0], r_S[..., 1], r_S[..., 2]
    lam = torch.stack([A00 * r0 + A01 * r1 + A02 * r2, A01 * r0 + A11 * r1 + A12 * r2,
                       A02 * r0 + A12 * r1 + A22 * r2], -1) * inv.unsqueeze(-1)
    return lam, ok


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
        l1, l2, ok = _solve_2x2(P_SS[..., 0, 0], P_SS[..., 0, 1], P_SS[..., 1, 1],
                                r_S[..., 0], r_S[..., 1], tiny)
        return torch.stack([l1, l2], -1), ok
    if k == 3:
        return _solve_3x3(P_SS[..., 0, 0], P_SS[..., 0, 1], P_SS[..., 0, 2], P_SS[..., 1, 1],
                          P_SS[..., 1, 2], P_SS[..., 2, 2], r_S)
    scale = diag.clamp(min=tiny).rsqrt()
    C = P_SS * scale.unsqueeze(-1) * scale.unsqueeze(-2)
    L, info = torch.linalg.cholesky_ex(C)
    piv = L.diagonal(dim1=-2, dim2=-1)
    ok = (info == 0) & (diag > tiny).all(-1) & (piv.square().amin(-1) > SINGULAR_PIVOT)
    eye = torch.eye(k, dtype=L.dtype, device=L.device)
    L = torch.where(ok[..., None, None], L, eye)
    y = torch.cholesky_solve((r_S * scale).unsqueeze(-1), L).squeeze(-1)
    return y * scale, ok


def _candidates(k, M, P, r, a0, W, device, points: bool = True, supports=None):
    """Multipliers, validity and (if ``points``) points of all ``k``-row active sets.

    Returns ``lam [b,C,k]``, ``ok [b,C]`` (nonsingular), ``a [b,C,n]`` (or None) and ``r_S [b,C,k]``.
    """
    if k == 1:
        lam, ok = _reduced_solve(P.diagonal(dim1=1, dim2=2).unsqueeze(-1).unsqueeze(-1), r.unsqueeze(-1))
        return lam, ok, (a0.unsqueeze(1) - lam * W) if points else None, r.unsqueeze(-1)
    S = subsets(M, k, device, supports)
    if S.shape[0] == 0:
        b = P.shape[0]
        z = P.new_zeros(b, 0, k)
        return z, torch.zeros(b, 0, dtype=torch.bool, device=device), (
            P.new_zeros(b, 0, a0.shape[-1]) if points else None), z
    if k == 2:
        i, j = S[:, 0], S[:, 1]
        diag = P.diagonal(dim1=1, dim2=2)
        pa, pd = diag.index_select(1, i), diag.index_select(1, j)
        pb = P.flatten(1).index_select(1, i * M + j)
        r1, r2 = r.index_select(1, i), r.index_select(1, j)
        l1, l2, ok = _solve_2x2(pa, pb, pd, r1, r2, torch.finfo(P.dtype).tiny ** 0.5)
        if not points:
            return torch.stack([l1, l2], -1), ok, None, torch.stack([r1, r2], -1)
        a = a0.unsqueeze(1) - l1.unsqueeze(-1) * W.index_select(1, i)
        a = a - l2.unsqueeze(-1) * W.index_select(1, j)
        return torch.stack([l1, l2], -1), ok, a, torch.stack([r1, r2], -1)
    if k == 3:  # the six entries of each symmetric 3 × 3 system by flat index_select (no big gathers)
        i, j, l = S[:, 0], S[:, 1], S[:, 2]
        Pf = P.flatten(1)
        entries = [Pf.index_select(1, u * M + v) for u, v in ((i, i), (i, j), (i, l), (j, j), (j, l), (l, l))]
        r_S = torch.stack([r.index_select(1, i), r.index_select(1, j), r.index_select(1, l)], -1)
        lam, ok = _solve_3x3(*entries, r_S)
        if not points:
            return lam, ok, None, r_S
        a = a0.unsqueeze(1) - lam[..., 0:1] * W.index_select(1, i)
        a = a - lam[..., 1:2] * W.index_select(1, j) - lam[..., 2:3] * W.index_select(1, l)
        return lam, ok, a, r_S
    r_S = r[:, S]
    lam, ok = _reduced_solve(P[:, S.unsqueeze(-1), S.unsqueeze(-2)], r_S)
    a = a0.unsqueeze(1) - (lam.unsqueeze(-1) * W[:, S]).sum(-2) if points else None
    return lam, ok, a, r_S


def _factor(H, F, G, h):
    """``a₀ = −H⁻¹F``, ``W = ḠH⁻¹``, ``P = ḠH⁻¹Ḡᵀ``, ``r = Ḡa₀ − h̄`` and the free cost ``½Fᵀa₀``."""
    if H.shape[-1] == 3:  # symmetric cofactor inverse
        (A00, A01, A02, A11, A12, A22), det = sym3_cofactors(
            H[:, 0, 0], H[:, 0, 1], H[:, 0, 2], H[:, 1, 1], H[:, 1, 2], H[:, 2, 2])
        inv_det = 1.0 / det
        Hinv = torch.stack([A00, A01, A02, A01, A11, A12, A02, A12, A22], -1).reshape(-1, 3, 3)
        Hinv = Hinv * inv_det[:, None, None]
    elif is_diagonal(H):  # e.g. the safety layer's diag(φ_H, φ_e): no factorisation needed
        Hinv = torch.diag_embed(1.0 / H.diagonal(dim1=-2, dim2=-1))
    else:
        L, _ = torch.linalg.cholesky_ex(H)
        Hinv = torch.cholesky_inverse(L)
    a0 = -(Hinv @ F.unsqueeze(-1)).squeeze(-1)
    W = G @ Hinv
    r = (G @ a0.unsqueeze(-1)).squeeze(-1) - h
    P = W @ G.transpose(1, 2)
    return a0, W, P, r, 0.5 * (F * a0).sum(-1)


def proof_tolerance(tol: float) -> float:
    """Relative violation under which a candidate point still counts as feasible where a check
    *proves infeasibility*: candidate points come from the reduced (normal-equation) systems,
    whose rounding grows with their conditioning — a relaxed CBF-QP with slack weight 1e4 and
    near-parallel rows (condition ~1e10) put the optimum's point 1e-7 off, and a tight
    tolerance then "proved" a feasible problem infeasible."""
    return max(tol, 1e-6)


def _select(best_obj, best, k, obj, sel, maximize: bool):
    """Fold the candidates of size ``k`` into the running best ``(k, index)`` (in place)."""
    if obj.shape[-1] == 0:  # every set of this size is structurally singular
        return
    if maximize:
        c, cidx = torch.where(sel, obj, -torch.inf).max(-1)
        better = c > best_obj
    else:
        c, cidx = torch.where(sel, obj, torch.inf).min(-1)
        better = c < best_obj
    best_obj.copy_(torch.where(better, c, best_obj))
    best[:, 0] = torch.where(better, k, best[:, 0])
    best[:, 1] = torch.where(better, cidx, best[:, 1])


def _dual_chunk(H, F, G, h, tol, supports=None):
    """Screen: ``(k, candidate index) [b, 2]`` of the dual-feasible candidate of largest cost.

    Computed in float32; the caller verifies the winner in float64 (module docstring).
    """
    H, F, G, h = H.float(), F.float(), G.float(), h.float()
    tol = max(tol, 1e-6)
    b, M, n = G.shape
    a0, W, P, r, obj0 = _factor(H, F, G, h)
    best_obj = obj0.clone()  # the empty set: the unconstrained minimiser
    best = torch.zeros(b, 2, dtype=torch.long, device=G.device)
    for k in range(1, min(n, M) + 1):
        lam, ok, _, r_S = _candidates(k, M, P, r, a0, W, G.device, points=False, supports=supports)
        obj = obj0.unsqueeze(1) + 0.5 * (lam * r_S).sum(-1)
        _select(best_obj, best, k, obj, ok & (lam >= -tol).all(-1), maximize=True)
    return best


def _small_sets_chunk(H, F, G, h, tol, supports=None):
    """First screen (float32): the empty set or a single row whose KKT point is primal and
    dual feasible — most CBF-QPs (few rows bind). ``(k, candidate) [b, 2]``, ``k = −1`` where
    neither is; those go to the dual screen. Verified in float64 by the caller like the rest."""
    H, F, G, h = H.float(), F.float(), G.float(), h.float()
    tol = max(tol, 1e-5)
    b, M, n = G.shape
    a0, W, P, r, _ = _factor(H, F, G, h)
    Gt_scaled, h_scaled, feasible0 = _scaled_rows(G, h, a0, r, tol)
    choice = torch.full((b, 2), -1, dtype=torch.long, device=G.device)
    choice[feasible0] = 0
    lam, ok, a, _ = _candidates(1, M, P, r, a0, W, G.device)
    viol = torch.baddbmm(-h_scaled, a, Gt_scaled).amax(-1)  # [b, M]
    good = ok & (viol <= tol) & (lam[..., 0] >= -tol * (1.0 + lam[..., 0].abs()))
    single = good.any(-1) & ~feasible0
    choice[single, 0] = 1
    choice[single, 1] = good.to(torch.int8).argmax(-1)[single]
    return choice


def _to_rows(choice, M: int, n: int, device, supports=None):
    """``(k, candidate index) [b, 2]`` -> active rows ``[b, n]`` (``-1`` padded)."""
    idx = torch.full((choice.shape[0], n), -1, dtype=torch.long, device=device)
    for k in range(1, min(n, M) + 1):
        sel = choice[:, 0] == k
        if sel.any():
            rows = subsets(M, k, device, supports)[choice[sel, 1]]
            idx[sel] = torch.cat([rows, rows.new_full((rows.shape[0], n - k), -1)], 1)
    return idx


def _scaled_rows(G, h, a0, r, tol):
    """Rows divided by their :func:`row_scale` (``Gᵀ [b,n,M]``, ``h [b,1,M]``, so that one
    ``baddbmm`` gives every candidate's scaled residuals) and whether ``a₀`` is feasible."""
    scale = row_scale(G, h, a0)
    return (G / scale.unsqueeze(-1)).transpose(1, 2), (h / scale).unsqueeze(1), (r / scale <= tol).all(-1)


def _solve_chunk(H, F, G, h, tol, supports=None):
    """Exhaustive primal + dual check of every candidate (exact fallback; detects infeasibility).

    The answer is the cheapest candidate that is primal and dual feasible, else the cheapest
    primal feasible one (degenerate cases), else — points off by rounding only — the cheapest
    within :func:`proof_tolerance` (the caller re-solves the chosen set's KKT system); the
    problem is infeasible when not even that exists. The looser tolerance never competes with
    the tight ones: a slightly infeasible point can be cheaper than the optimum."""
    b, M, n = G.shape
    a0, W, P, r, obj0 = _factor(H, F, G, h)
    Gt_scaled, h_scaled, feasible0 = _scaled_rows(G, h, a0, r, tol)
    loose = proof_tolerance(tol)
    inf = torch.full_like(obj0, torch.inf)

    tiers = [torch.where(feasible0, obj0, inf) for _ in range(3)]  # primal + dual, primal, loosely primal
    tiers[2] = torch.where((r / row_scale(G, h, a0) <= loose).all(-1), obj0, inf)
    picks = [torch.zeros(b, 2, dtype=torch.long, device=G.device) for _ in range(3)]  # (k, candidate)
    for k in range(1, min(n, M) + 1):
        lam, ok, a, r_S = _candidates(k, M, P, r, a0, W, G.device, supports=supports)
        viol = torch.baddbmm(-h_scaled, a, Gt_scaled).amax(-1)  # [b, C]
        primal = ok & (viol <= tol)
        obj = obj0.unsqueeze(1) + 0.5 * (lam * r_S).sum(-1)
        for tier, pick, sel in zip(tiers, picks, (primal & dual_feasible(lam, tol), primal, ok & (viol <= loose)),
                                   strict=True):
            _select(tier, pick, k, obj, sel, False)
    choice, feasible = picks[2], torch.isfinite(tiers[2])
    for tier, pick in ((tiers[1], picks[1]), (tiers[0], picks[0])):  # the tighter tier wins where it exists
        found = torch.isfinite(tier)
        choice = torch.where(found.unsqueeze(-1), pick, choice)
        feasible = feasible | found

    idx = _to_rows(choice, M, n, G.device, supports)
    status = torch.where(
        feasible,
        torch.full_like(choice[:, 0], QPStatus.OPTIMAL),
        torch.full_like(choice[:, 0], QPStatus.INFEASIBLE),
    ).to(torch.int8)
    return idx, status


def _any_feasible_chunk(H, F, G, h, tol, supports=None):
    """``[b]`` bool: some candidate KKT point is primal feasible (within :func:`proof_tolerance`).
    False proves infeasibility: a feasible strictly convex QP has its optimum at one of the
    candidates."""
    tol = proof_tolerance(tol)
    b, M, n = G.shape
    a0, W, P, r, _ = _factor(H, F, G, h)
    Gt_scaled, h_scaled, found = _scaled_rows(G, h, a0, r, tol)
    for k in range(1, min(n, M) + 1):
        _, ok, a, _ = _candidates(k, M, P, r, a0, W, G.device, supports=supports)
        viol = torch.baddbmm(-h_scaled, a, Gt_scaled).amax(-1)
        found = found | (ok & (viol <= tol)).any(-1)
    return found


@lru_cache(maxsize=64)
def _padded_subsets_cpu(supports: tuple[int, ...], n: int) -> torch.Tensor:
    """Every structurally nonsingular subset of size ``1..n`` of the rows, padded to ``n``
    with the index ``M`` (a dummy row): ``[C, n]`` long."""
    M = len(supports)
    parts = [torch.full((1, n), M, dtype=torch.long)]  # the empty set
    for k in range(1, min(n, M) + 1):
        sub = _subsets_cpu(M, k) if k == 1 else _structural_subsets_cpu(supports, k)
        parts.append(torch.cat([sub, torch.full((sub.shape[0], n - k), M, dtype=torch.long)], 1))
    return torch.cat(parts)


def _unrolled_cholesky_solve(A: torch.Tensor, b: torch.Tensor):
    """``A x = b`` for SPD ``A [..., n, n]`` with unit diagonal (pre-scaled), by a Cholesky
    factorisation unrolled over the ``n ≤ 6`` entries (elementwise ops on the whole batch:
    much cheaper than batched LAPACK on thousands of tiny matrices). Returns ``(x, ok)``;
    ``ok`` False where a pivot falls below :data:`SINGULAR_PIVOT`."""
    n = A.shape[-1]
    L = [[None] * n for _ in range(n)]
    ok = torch.ones(A.shape[:-2], dtype=torch.bool, device=A.device)
    one = torch.ones_like(A[..., 0, 0])
    for j in range(n):
        d = A[..., j, j] - sum((L[j][k] * L[j][k] for k in range(j)), torch.zeros_like(one))
        good = d > SINGULAR_PIVOT
        ok = ok & good
        L[j][j] = torch.where(good, d, one).sqrt()
        for i in range(j + 1, n):
            L[i][j] = (A[..., i, j] - sum((L[i][k] * L[j][k] for k in range(j)), torch.zeros_like(one))) / L[j][j]
    y = []
    for i in range(n):  # L y = b
        y.append((b[..., i] - sum((L[i][k] * y[k] for k in range(i)), torch.zeros_like(one))) / L[i][i])
    x = [None] * n
    for i in reversed(range(n)):  # Lᵀ x = y
        x[i] = (y[i] - sum((L[k][i] * x[k] for k in range(i + 1, n)), torch.zeros_like(one))) / L[i][i]
    return torch.stack(x, -1), ok


def _dense_choice(H, F, G, h, tol, supports):
    """One-shot screen over every candidate: ``(idx [B, n] (−1 padded), found [B], feasible [B])``.

    All ``C`` candidates of every size are padded to ``n`` rows (padding rows: identity, zero
    right-hand side, so their multipliers are 0) and solved in one batched call; a candidate
    is the answer when it is nonsingular, primal and dual feasible. ``feasible`` is False
    when no candidate point is primal feasible (then the problem is infeasible)."""
    B, M, n = G.shape
    S = _padded_subsets_cpu(supports, n).to(G.device)  # [C, n]
    real = S < M
    a0, W, P, r, _ = _factor(H, F, G, h)
    Pp = torch.nn.functional.pad(P, (0, 1, 0, 1))
    P_SS = Pp[:, S.unsqueeze(-1), S.unsqueeze(-2)]  # [B, C, n, n]
    both = real.unsqueeze(-1) & real.unsqueeze(-2)
    eye = torch.eye(n, dtype=P.dtype, device=P.device)
    P_SS = torch.where(both, P_SS, eye)
    r_S = torch.where(real, torch.nn.functional.pad(r, (0, 1))[:, S], 0.0)  # [B, C, n]
    diag = P_SS.diagonal(dim1=-2, dim2=-1)
    scale = diag.clamp(min=torch.finfo(P.dtype).tiny ** 0.5).rsqrt()
    y, ok = _unrolled_cholesky_solve(P_SS * scale.unsqueeze(-1) * scale.unsqueeze(-2), r_S * scale)
    lam = y * scale  # [B, C, n]
    Wp = torch.nn.functional.pad(W, (0, 0, 0, 1))  # a zero row for the padding index
    a = a0.unsqueeze(1) - (lam.unsqueeze(-1) * Wp[:, S]).sum(-2)  # [B, C, n]
    Gt_scaled, h_scaled, _ = _scaled_rows(G, h, a0, r, tol)
    viol = torch.baddbmm(-h_scaled, a, Gt_scaled).amax(-1)
    primal = ok & (viol <= tol)
    valid = primal & dual_feasible(lam, tol)
    pick = valid.to(torch.int8).argmax(-1)  # first valid candidate
    idx = torch.where(real[pick], S[pick], -1)
    return idx, valid.any(-1), (ok & (viol <= proof_tolerance(tol))).any(-1)


def _chunked(fn, H, F, G, h, tol, per_problem: int, supports):
    B = G.shape[0]
    if B == 0:
        return [fn(H, F, G, h, tol, supports)]
    chunk = max(1, MAX_WORK_ELEMENTS // max(1, per_problem))
    return [fn(H[i : i + chunk], F[i : i + chunk], G[i : i + chunk], h[i : i + chunk], tol, supports)
            for i in range(0, B, chunk)]


def _kkt_holds(H, F, G, h, idx, tol):
    """KKT point of the active set ``idx`` and whether it is optimal (primal and dual feasible)."""
    x, lam, ok = solve_equality_qp(H, F, G, h, idx, idx >= 0)
    viol = ((G @ x.unsqueeze(-1)).squeeze(-1) - h) / row_scale(G, h, x)
    return x, lam, ok, ok & (viol <= tol).all(-1) & dual_feasible(lam, tol)


def solve_enumeration(H, F, G, h, tol: float = 1e-9, warm: torch.Tensor | None = None):
    """Optimal active set of every problem by enumeration, with its KKT point.

    Screen, verify, fallback as in the module docstring. ``warm [B,n]`` (rows, ``-1``
    padded, ascending): a guessed active set per problem (e.g. the previous env step's),
    checked first; the problems whose guess satisfies the KKT conditions are solved by that
    one linear solve (exact: for a convex QP with ``H ≻ 0`` a KKT point is the optimum), the
    others are enumerated.

    Args:
        H ``[B,n,n]`` (PD, symmetric), F ``[B,n]``, G ``[B,M,n]``, h ``[B,M]``, all float64.
        tol: relative primal / dual feasibility tolerance.

    Returns:
        ``idx [B,n]`` (active rows, ``-1`` padded), ``status [B]`` (int8 :class:`QPStatus`),
        ``x [B,n]``, ``lam [B,M]`` and ``ok [B]`` (nonsingular KKT system).
    """
    if warm is not None:
        x, lam, ok, good = _kkt_holds(H, F, G, h, warm, tol)
        status = torch.full((G.shape[0],), QPStatus.OPTIMAL, dtype=torch.int8, device=G.device)
        if good.all():
            return warm, status, x, lam, ok
        rest = (~good).nonzero().squeeze(-1)
        idx_r, status_r, x_r, lam_r, ok_r = solve_enumeration(H[rest], F[rest], G[rest], h[rest], tol)
        return (warm.index_put((rest,), idx_r), status.index_put((rest,), status_r), x.index_put((rest,), x_r),
                lam.index_put((rest,), lam_r), ok.index_put((rest,), ok_r))
    B, M, n = G.shape
    if n == 2:
        return solve_planar(H, F, G, h, tol)
    supports = row_supports(G)
    C = n_structural_candidates(supports, n)
    status = torch.full((B,), QPStatus.OPTIMAL, dtype=torch.int8, device=G.device)
    proven_infeasible = None
    if B * C <= DENSE_MAX_PAIRS and DENSE_MIN_VARIABLES <= n <= DENSE_MAX_VARIABLES:
        idx, _, any_primal = _dense_choice(H, F, G, h, tol, supports)
        proven_infeasible = ~any_primal
    else:
        choice = torch.cat(_chunked(_small_sets_chunk, H, F, G, h, tol, M * M + M * n, supports))
        rest = (choice[:, 0] < 0).nonzero().squeeze(-1)
        if rest.numel():
            choice[rest] = torch.cat(_chunked(_dual_chunk, H[rest], F[rest], G[rest], h[rest], tol, C * n * n,
                                              supports))
        idx = _to_rows(choice, M, n, G.device, supports)
    x, lam, ok, good = _kkt_holds(H, F, G, h, idx, tol)
    if proven_infeasible is not None:
        status = torch.where(proven_infeasible & ~good, torch.full_like(status, QPStatus.INFEASIBLE), status)
        good = good | proven_infeasible
    if good.all():
        return idx, status, x, lam, ok
    rest = (~good).nonzero().squeeze(-1)
    # most failures are infeasible problems: prove it cheaply, enumerate only the others
    feas = torch.cat(_chunked(_any_feasible_chunk, H[rest], F[rest], G[rest], h[rest], tol, C * max(M, n),
                              supports))
    status[rest[~feas]] = QPStatus.INFEASIBLE
    rest = rest[feas]
    if rest.numel():
        outs = _chunked(_solve_chunk, H[rest], F[rest], G[rest], h[rest], tol, C * max(M, n), supports)
        idx_r, status_r = torch.cat([o[0] for o in outs]), torch.cat([o[1] for o in outs])
        x_r, lam_r, ok_r = solve_equality_qp(H[rest], F[rest], G[rest], h[rest], idx_r, idx_r >= 0)
        idx, status = idx.index_put((rest,), idx_r), status.index_put((rest,), status_r)
        x, lam, ok = x.index_put((rest,), x_r), lam.index_put((rest,), lam_r), ok.index_put((rest,), ok_r)
    return idx, status, x, lam, ok
