"""The equality-constrained KKT system of an active set, shared by forward polish and backward.

For an active set ``S`` (at most ``n`` rows of ``Ḡ``, stored padded as an index tensor
``idx [B, n]`` with a mask), the KKT matrix is

    K = [[H, G_Sᵀ],
         [G_S, 0 ]]

padded to ``[B, 2n, 2n]``: unused slots get a zero row in ``G_S`` and a one on the
diagonal, so their multiplier is exactly zero. ``K`` is symmetric, which makes the
adjoint (backward) solve the same linear system as the forward one (OptNet, paper eq. ``diff``).
"""

from __future__ import annotations

import torch


def gather_rows(G: torch.Tensor, h: torch.Tensor, idx: torch.Tensor, mask: torch.Tensor):
    """Rows of ``G [B,M,n]`` / ``h [B,M]`` at ``idx [B,k]``; masked-out slots are zero."""
    n = G.shape[-1]
    safe = idx.clamp(min=0)
    GS = torch.gather(G, 1, safe.unsqueeze(-1).expand(-1, -1, n)) * mask.unsqueeze(-1)
    hS = torch.gather(h, 1, safe) * mask
    return GS, hS


def kkt_matrix(H: torch.Tensor, GS: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Padded KKT matrix ``[B, n+k, n+k]`` for active rows ``GS [B,k,n]`` with ``mask [B,k]``."""
    B, k, n = GS.shape
    K = H.new_zeros(B, n + k, n + k)
    K[:, :n, :n] = H
    K[:, :n, n:] = GS.transpose(1, 2)
    K[:, n:, :n] = GS
    K[:, n:, n:] = torch.diag_embed((~mask).to(H.dtype))
    return K


def _solve_kkt_2(H, GS, mask, top, bottom):
    """Closed-form solve of the padded KKT system for two variables (``k ≤ 2`` rows).

    ``[[H, G_Sᵀ], [G_S, 0]] [x; y] = [top; bottom]`` by the Schur complement
    ``P y = G_S H⁻¹ top − bottom`` (``P = G_S H⁻¹ G_Sᵀ``, identity on unused slots),
    ``x = H⁻¹ (top − G_Sᵀ y)``; elementwise, which beats batched LAPACK on 2 × 2 blocks.
    Returns ``x [B,2]``, ``y [B,2]`` and ``ok [B]``.
    """
    a, b, d = H[:, 0, 0], H[:, 0, 1], H[:, 1, 1]
    inv = 1.0 / (a * d - b * b)
    W0 = (d.unsqueeze(-1) * GS[..., 0] - b.unsqueeze(-1) * GS[..., 1]) * inv.unsqueeze(-1)  # [B,2]
    W1 = (a.unsqueeze(-1) * GS[..., 1] - b.unsqueeze(-1) * GS[..., 0]) * inv.unsqueeze(-1)
    t0 = (d * top[:, 0] - b * top[:, 1]) * inv
    t1 = (a * top[:, 1] - b * top[:, 0]) * inv
    unused = (~mask).to(H.dtype)
    p00 = W0[:, 0] * GS[:, 0, 0] + W1[:, 0] * GS[:, 0, 1] + unused[:, 0]
    p11 = W0[:, 1] * GS[:, 1, 0] + W1[:, 1] * GS[:, 1, 1] + unused[:, 1]
    p01 = W0[:, 0] * GS[:, 1, 0] + W1[:, 0] * GS[:, 1, 1]
    r0 = GS[:, 0, 0] * t0 + GS[:, 0, 1] * t1 - bottom[:, 0]
    r1 = GS[:, 1, 0] * t0 + GS[:, 1, 1] * t1 - bottom[:, 1]
    det = p00 * p11 - p01 * p01
    ok = det != 0
    inv_det = 1.0 / torch.where(ok, det, torch.ones_like(det))
    y0 = (p11 * r0 - p01 * r1) * inv_det * mask[:, 0]
    y1 = (p00 * r1 - p01 * r0) * inv_det * mask[:, 1]
    x = torch.stack([t0 - W0[:, 0] * y0 - W0[:, 1] * y1, t1 - W1[:, 0] * y0 - W1[:, 1] * y1], -1)
    y = torch.stack([y0, y1], -1)
    ok = ok & torch.isfinite(x).all(-1) & torch.isfinite(y).all(-1)
    return x, y, ok


def solve_active_set(H, F, G, h, idx, mask):
    """Solve the QP with the rows ``idx`` held as equalities.

    Args:
        H: ``[B,n,n]`` PD; F: ``[B,n]``; G: ``[B,M,n]``; h: ``[B,M]``.
        idx: ``[B,k]`` row indices (``k ≤ n``), mask: ``[B,k]`` which slots are used.

    Returns:
        ``x [B,n]``, ``lam [B,M]`` (multipliers scattered to rows; zero off the set),
        ``ok [B]`` (the KKT matrix was nonsingular and the result finite).
    """
    B, M, n = G.shape
    GS, hS = gather_rows(G, h, idx, mask)
    if n == 2 and idx.shape[1] == 2:
        x, lam_S, ok = _solve_kkt_2(H, GS, mask, -F, hS)
        x, lam_S = x * ok.unsqueeze(-1), lam_S * ok.unsqueeze(-1)
    else:
        K = kkt_matrix(H, GS, mask)
        rhs = torch.cat([-F, hS], dim=1).unsqueeze(-1)
        sol, info = torch.linalg.solve_ex(K, rhs)
        sol = sol.squeeze(-1)
        ok = (info == 0) & torch.isfinite(sol).all(-1)
        sol = torch.where(ok.unsqueeze(-1), sol, torch.zeros_like(sol))
        x, lam_S = sol[:, :n], sol[:, n:] * mask
    lam = H.new_zeros(B, M).scatter_add_(1, idx.clamp(min=0), lam_S)
    return x, lam, ok


def kkt_backward(H, G, x, lam, idx, mask, grad_x, solved):
    """Implicit gradients of ``x*(H, F, G, h)`` for a loss with ``∂L/∂x = grad_x``.

    Solves ``K [dx; dy] = [−grad_x; 0]`` and returns (paper eqs. ``par_deriv``, ``par_deriv_2``)
    ``∂L/∂H = ½(dx xᵀ + x dxᵀ)``, ``∂L/∂F = dx``, ``∂L/∂G = λ dxᵀ + dy xᵀ`` (active rows)
    and ``∂L/∂h = −dy``. Problems with ``solved == False`` get zero gradients.

    Shapes: H ``[B,n,n]``, G ``[B,M,n]``, x ``[B,n]``, lam ``[B,M]``, idx/mask ``[B,k]``.
    """
    B, M, n = G.shape
    GS, _ = gather_rows(G, lam.new_zeros(B, M), idx, mask)
    if n == 2 and idx.shape[1] == 2:
        dx, dy_S, ok = _solve_kkt_2(H, GS, mask, -grad_x, grad_x.new_zeros(B, 2))
        good = (solved & ok).unsqueeze(-1)
        dx, dy_S = torch.where(good, dx, 0.0), torch.where(good, dy_S, 0.0)
    else:
        K = kkt_matrix(H, GS, mask)
        rhs = torch.cat([-grad_x, grad_x.new_zeros(B, idx.shape[1])], dim=1).unsqueeze(-1)
        sol, info = torch.linalg.solve_ex(K, rhs)
        sol = sol.squeeze(-1)
        good = solved & (info == 0) & torch.isfinite(sol).all(-1)
        sol = torch.where(good.unsqueeze(-1), sol, torch.zeros_like(sol))
        dx, dy_S = sol[:, :n], sol[:, n:] * mask
    dy = x.new_zeros(B, M).scatter_add_(1, idx.clamp(min=0), dy_S)
    grad_H = 0.5 * (dx.unsqueeze(-1) * x.unsqueeze(-2) + x.unsqueeze(-1) * dx.unsqueeze(-2))
    grad_G = lam.unsqueeze(-1) * dx.unsqueeze(-2) + dy.unsqueeze(-1) * x.unsqueeze(-2)
    return grad_H, dx, grad_G, -dy
