"""Batched primal-dual interior-point method (Mehrotra predictor-corrector) for general sizes.

Solves ``min ½xᵀHx + Fᵀx  s.t.  Gx + s = h, s ≥ 0`` for every problem of a batch at once,
with per-problem convergence: a problem that has converged (or is certified infeasible)
is frozen, so one hard problem never changes the others. Each iteration solves the
reduced Newton system ``(H + Gᵀ diag(z/s) G) dx = rhs`` by a batched Cholesky factorisation.
The result is then *polished* (:func:`polish`): an active set read off the iterate is refined
until its equality-constrained KKT point is verified, which gives float64-exact solutions.
"""

from __future__ import annotations

import torch

from .kkt import dual_feasible, row_scale, solve_equality_qp
from .status import QPStatus


def _max_step(v: torch.Tensor, dv: torch.Tensor) -> torch.Tensor:
    """Largest ``α ∈ (0, 1]`` with ``v + α dv ≥ 0`` per problem (``v > 0``)."""
    ratio = torch.where(dv < 0, -v / dv.clamp(max=-1e-300), torch.full_like(v, torch.inf))
    return ratio.amin(-1).clamp(max=1.0) if v.shape[-1] else v.new_ones(v.shape[0])


def _newton(G, Gt, Lk, D, rd, rp, s, z, rc):
    """Newton direction of the KKT system with complementarity residual ``rc``."""
    rhs = -rd - (Gt @ (D * rp - rc / s).unsqueeze(-1)).squeeze(-1)
    dx = torch.cholesky_solve(rhs.unsqueeze(-1), Lk).squeeze(-1)
    ds = -rp - (G @ dx.unsqueeze(-1)).squeeze(-1)
    dz = (-rc - z * ds) / s
    return dx, ds, dz


def solve_interior_point(H, F, G, h, tol: float = 1e-10, max_iter: int = 60, leftover: int = 0):
    """Interior-point solve of a float64 batch.

    Args:
        H ``[B,n,n]`` PD symmetric, F ``[B,n]``, G ``[B,M,n]``, h ``[B,M]`` (finite).
        tol: tolerance on the scaled residuals and the duality measure.
        max_iter: iteration cap; problems not converged by then get ``MAX_ITER``.
        leftover: stop as soon as at most this many problems are still iterating (they keep
            ``MAX_ITER``; the caller settles them another way).

    Returns:
        ``x [B,n]``, ``z [B,M]`` (multipliers), ``s [B,M]`` (slacks), ``status [B]`` int8.
    """
    B, M, n = G.shape
    Gt = G.transpose(1, 2)
    L0, _ = torch.linalg.cholesky_ex(H)
    x = torch.cholesky_solve(-F.unsqueeze(-1), L0).squeeze(-1)
    s = (h - (G @ x.unsqueeze(-1)).squeeze(-1)).clamp(min=1.0)
    z = torch.ones_like(s)
    status = torch.full((B,), QPStatus.MAX_ITER, dtype=torch.int8, device=G.device)
    active = torch.ones(B, dtype=torch.bool, device=G.device)
    scale_d = 1.0 + F.abs().amax(-1)
    scale_p = 1.0 + h.abs().amax(-1) if M else torch.ones_like(scale_d)
    for _ in range(max_iter):
        rd = (H @ x.unsqueeze(-1)).squeeze(-1) + F + (Gt @ z.unsqueeze(-1)).squeeze(-1)
        rp = (G @ x.unsqueeze(-1)).squeeze(-1) + s - h
        mu = (s * z).sum(-1) / max(M, 1)
        res_d = rd.abs().amax(-1) / scale_d
        res_p = rp.abs().amax(-1) / scale_p if M else torch.zeros_like(res_d)
        converged = (res_d <= tol) & (res_p <= tol) & (mu <= tol * scale_d * scale_p)
        # Farkas certificate: z ≥ 0 with Gᵀz ≈ 0 and hᵀz < 0 proves infeasibility.
        zn = z / z.sum(-1, keepdim=True).clamp(min=1e-300)
        hz = (h * zn).sum(-1)
        gz = (Gt @ zn.unsqueeze(-1)).squeeze(-1).abs().amax(-1)
        infeasible = (hz < -1e-9 * scale_p) & (gz <= 1e-7 * hz.abs()) & ~converged
        status = torch.where(active & converged, torch.full_like(status, QPStatus.OPTIMAL), status)
        status = torch.where(
            active & infeasible, torch.full_like(status, QPStatus.INFEASIBLE), status
        )
        active = active & ~converged & ~infeasible
        if int(active.sum()) <= leftover:
            break
        D = z / s
        K = H + Gt @ (D.unsqueeze(-1) * G)
        Lk, info = torch.linalg.cholesky_ex(K)
        eye = torch.eye(n, dtype=H.dtype, device=H.device)
        bad = info > 0
        Lk = torch.where(bad[:, None, None], eye, Lk)

        dx, ds, dz = _newton(G, Gt, Lk, D, rd, rp, s, z, s * z)
        a_aff = torch.minimum(_max_step(s, ds), _max_step(z, dz))
        mu_aff = ((s + a_aff[:, None] * ds) * (z + a_aff[:, None] * dz)).sum(-1) / max(M, 1)
        sigma = (mu_aff / mu.clamp(min=1e-300)).clamp(0.0, 1.0) ** 3
        rc = s * z + ds * dz - (sigma * mu).unsqueeze(-1)
        dx, ds, dz = _newton(G, Gt, Lk, D, rd, rp, s, z, rc)
        alpha = 0.99 * torch.minimum(_max_step(s, ds), _max_step(z, dz))
        alpha = torch.where(active & ~bad, alpha, torch.zeros_like(alpha)).unsqueeze(-1)
        x = x + alpha * dx
        s = (s + alpha * ds).clamp(min=1e-300)
        z = (z + alpha * dz).clamp(min=1e-300)
    return x, z, s, status


def active_set_from_ip(G: torch.Tensor, z: torch.Tensor, s: torch.Tensor):
    """Active rows of an interior-point solution.

    Rows with ``z > s`` are taken in decreasing ``z`` and kept while linearly independent of
    those already kept (Gram-Schmidt), at most ``n`` of them, so that duplicated or dependent
    constraints still give a nonsingular KKT system. Returns ``idx [B,n]`` (``-1`` padded) and
    ``mask [B,n]``.
    """
    B, M, n = G.shape
    k = min(2 * n, M)
    idx = torch.full((B, n), -1, dtype=torch.long, device=G.device)
    if k == 0:
        return idx, idx >= 0
    score = torch.where(z > s, z, torch.full_like(z, -1.0))
    top, order = score.topk(k, dim=-1)
    basis = G.new_zeros(B, n, n)  # orthonormal rows of the kept constraints
    count = torch.zeros(B, dtype=torch.long, device=G.device)
    for c in range(k):
        g = torch.gather(G, 1, order[:, c, None, None].expand(B, 1, n)).squeeze(1)
        resid = g - ((basis @ g.unsqueeze(-1)) * basis).sum(1)
        norm = resid.norm(dim=-1)
        take = (top[:, c] > 0) & (norm > 1e-7 * g.norm(dim=-1)) & (count < n)
        slot = count.clamp(max=n - 1)
        new_row = resid / norm.clamp(min=1e-300).unsqueeze(-1)
        basis = torch.where(
            (take.unsqueeze(-1) & (torch.arange(n, device=G.device) == slot.unsqueeze(-1))).unsqueeze(-1),
            new_row.unsqueeze(1), basis,
        )
        idx = torch.where(
            take.unsqueeze(-1) & (torch.arange(n, device=G.device) == slot.unsqueeze(-1)),
            order[:, c : c + 1], idx,
        )
        count = count + take.long()
    return idx, idx >= 0


def polish(H, F, G, h, x, z, s, status, tol: float = 1e-9, rounds: int = 4):
    """Replace interior-point solutions by the exact KKT point of their active set.

    The active set read off the iterate (:func:`active_set_from_ip`) is refined by a few
    primal active-set rounds — drop the row of most negative multiplier, else add the most
    violated row — until its KKT point is primal and dual feasible (to ``tol``), which
    certifies optimality (also for problems that hit the iteration cap). Elsewhere the
    interior-point iterate is kept. Returns ``x, lam, idx, mask, status, verified``.
    """
    B, M, n = G.shape
    idx, mask = active_set_from_ip(G, z, s)
    slots = torch.arange(n, device=G.device)
    scale = row_scale(G, h, x)
    for r in range(rounds + 1):
        xp, lam, ok = solve_equality_qp(H, F, G, h, idx, mask)
        viol = ((G @ xp.unsqueeze(-1)).squeeze(-1) - h) / scale
        lam_S = torch.where(mask, torch.gather(lam, 1, idx.clamp(min=0)), torch.zeros_like(xp))
        primal, dual = (viol <= tol).all(-1), dual_feasible(lam, tol)
        good = ok & primal & dual & (status != QPStatus.INFEASIBLE)
        if r == rounds or good.all():
            break
        # drop the most negative multiplier where dual infeasible
        drop_slot = lam_S.argmin(-1)
        drop = ~good & ~dual
        mask = mask & ~(drop.unsqueeze(-1) & (slots == drop_slot.unsqueeze(-1)))
        # else add the most violated row into the first free slot
        q = viol.argmax(-1)
        free = ~mask
        add = ~good & dual & ~primal & free.any(-1) & ok
        first_free = free.to(torch.int8).argmax(-1)
        put = add.unsqueeze(-1) & (slots == first_free.unsqueeze(-1))
        idx = torch.where(put, q.unsqueeze(-1), idx)
        mask = mask | put
        idx = torch.where(mask, idx, torch.full_like(idx, -1))
    status = torch.where(good, torch.full_like(status, QPStatus.OPTIMAL), status)
    x_out = torch.where(good.unsqueeze(-1), xp, x)
    z_act = torch.where(mask, torch.gather(z, 1, idx.clamp(min=0)), torch.zeros_like(mask, dtype=z.dtype))
    lam_ip = z.new_zeros(z.shape).scatter_add_(1, idx.clamp(min=0), z_act)
    lam_out = torch.where(good.unsqueeze(-1), lam, lam_ip)
    return x_out, lam_out, idx, mask, status, good
