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

#: Active sets whose reduced system has (normalised) pivots below this are singular
#: (enumeration and the two-variable solver).
SINGULAR_PIVOT = 1e-12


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


def _solve_padded(H, GS, mask, top, bottom):
    """Solve ``K [x; y] = [top; bottom]`` for the padded KKT matrix of ``GS`` / ``mask``.

    Returns ``x [B,n]``, ``y [B,k]`` (zero on unused slots) and ``ok [B]``; where the
    matrix is singular or the result not finite, ``x`` and ``y`` are zero and ``ok`` False.
    """
    n = H.shape[-1]
    rhs = torch.cat([top, bottom], dim=1).unsqueeze(-1)
    sol, info = torch.linalg.solve_ex(kkt_matrix(H, GS, mask), rhs)
    sol = sol.squeeze(-1)
    ok = (info == 0) & torch.isfinite(sol).all(-1)
    sol = torch.where(ok.unsqueeze(-1), sol, torch.zeros_like(sol))
    return sol[:, :n], sol[:, n:] * mask, ok


def scatter_rows(values_S, idx, n_rows: int):
    """Values of the active slots ``[B,k]`` scattered to their rows ``[B, n_rows]``."""
    return values_S.new_zeros(values_S.shape[0], n_rows).scatter_add_(1, idx.clamp(min=0), values_S)


def row_scale(G: torch.Tensor, h: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``[B,M]`` scale of each row's residual at points of size ``x`` (``[B,n]``):
    ``1 + |h_i| + ‖g_i‖₁ (1 + ‖x‖∞)``; a row counts as satisfied when
    ``(g_i·a − h_i) / scale_i ≤ tol``."""
    return 1.0 + h.abs() + G.abs().sum(-1) * (1.0 + x.abs().amax(-1, keepdim=True))


def dual_feasible(lam: torch.Tensor, tol: float) -> torch.Tensor:
    """``[B]``: every multiplier ``≥ −tol (1 + max |λ|)``."""
    return lam.amin(-1) >= -tol * (1.0 + lam.abs().amax(-1))


def solve_equality_qp(H, F, G, h, idx, mask):
    """Solve the QP with the rows ``idx`` held as equalities.

    Args:
        H: ``[B,n,n]`` PD; F: ``[B,n]``; G: ``[B,M,n]``; h: ``[B,M]``.
        idx: ``[B,k]`` row indices (``k ≤ n``), mask: ``[B,k]`` which slots are used.

    Returns:
        ``x [B,n]``, ``lam [B,M]`` (multipliers scattered to rows; zero off the set),
        ``ok [B]`` (the KKT matrix was nonsingular and the result finite).
    """
    GS, hS = gather_rows(G, h, idx, mask)
    x, lam_S, ok = _solve_padded(H, GS, mask, -F, hS)
    return x, scatter_rows(lam_S, idx, G.shape[1]), ok


def kkt_backward(H, G, x, lam, idx, mask, grad_x, solved):
    """Implicit gradients of ``x*(H, F, G, h)`` for a loss with ``∂L/∂x = grad_x``.

    Solves ``K [dx; dy] = [−grad_x; 0]`` and returns (paper eqs. ``par_deriv``, ``par_deriv_2``)
    ``∂L/∂H = ½(dx xᵀ + x dxᵀ)``, ``∂L/∂F = dx``, ``∂L/∂G = λ dxᵀ + dy xᵀ`` (active rows)
    and ``∂L/∂h = −dy``. Problems with ``solved == False`` get zero gradients.

    Shapes: H ``[B,n,n]``, G ``[B,M,n]``, x ``[B,n]``, lam ``[B,M]``, idx/mask ``[B,k]``.
    """
    B, M, n = G.shape
    GS, _ = gather_rows(G, lam, idx, mask)
    dx, dy_S, ok = _solve_padded(H, GS, mask, -grad_x, grad_x.new_zeros(B, idx.shape[1]))
    keep = (solved & ok).unsqueeze(-1)
    dx, dy_S = dx * keep, dy_S * keep
    dy = scatter_rows(dy_S, idx, M)
    grad_H = 0.5 * (dx.unsqueeze(-1) * x.unsqueeze(-2) + x.unsqueeze(-1) * dx.unsqueeze(-2))
    grad_G = lam.unsqueeze(-1) * dx.unsqueeze(-2) + dy.unsqueeze(-1) * x.unsqueeze(-2)
    return grad_H, dx, grad_G, -dy
