"""The safety QP with its CLF slacks solved in closed form (two controls, torch methods).

At the optimum each slack is ``e_j = max(0, c_j·u − d_j)`` (rows ``c_j·u − e_j ≤ d_j``, cost
``½ w_j e_j²``, ``e`` free), so the QP over ``[u, e]`` is the convex, piecewise quadratic
``min ½uᵀH_u u + F_uᵀu + Σ_j ½ w_j max(0, c_j·u − d_j)²`` over ``u`` with the same hard rows.
Each activity pattern ``P`` of the CLFs gives one QP over ``u`` alone (``H_u + Σ_{j∈P} w_j c_j
c_jᵀ``, ``F_u − Σ_{j∈P} w_j d_j c_j``); they are all hard-feasible or none is, and the solution
of smallest true cost is the optimum. With two controls that is ``2^n_clf`` two-variable QPs
(closed-form enumeration) instead of one QP with ``2 + n_clf`` variables. Gradients flow through
the chosen pattern. The patterns' costs are formed in float64 (``w c cᵀ`` can dwarf ``H_u``).
"""

from __future__ import annotations

import torch

from ..qp import QPStatus, solve_qp


def activity_patterns(nc: int, like: torch.Tensor) -> torch.Tensor:
    """``[2^nc, nc]`` every 0/1 activity pattern of ``nc`` CLFs (dtype / device of ``like``)."""
    bits = torch.arange(1 << nc, device=like.device).unsqueeze(1) >> torch.arange(nc, device=like.device)
    return (bits & 1).to(like.dtype)


def solve_slacks_eliminated(H, F, G, h, lb, ub, nu: int, nc: int, method: str = "auto"):
    """The hard safety QP over ``[u, e]`` (its first ``nc`` rows the CLF rows, the slacks free with
    a diagonal cost) solved through its slack-free patterns.

    Shapes (``A`` agents, ``n = nu + nc``): H ``[A, n, n]``, F ``[A, n]``, G ``[A, M, n]``, h ``[A, M]``,
    lb, ub ``[A, n]``. Returns ``z = [u, e] [A, n]`` and the status ``[A]``.
    """
    A = H.shape[0]
    dtype = H.dtype
    H64, F64, G64, h64, lb64, ub64 = (t.double() for t in (H, F, G, h, lb, ub))
    H_u, F_u = H64[:, :nu, :nu], F64[:, :nu]
    c, d = G64[:, :nc, :nu], h64[:, :nc]
    w = torch.diagonal(H64, dim1=1, dim2=2)[:, nu:]
    Gh, hh, lbh, ubh = G64[:, nc:, :nu], h64[:, nc:], lb64[:, :nu], ub64[:, :nu]
    P = activity_patterns(nc, c)  # [K, nc]
    K = P.shape[0]
    wc = w.unsqueeze(-1) * c  # [A, nc, nu]
    H_P = H_u.unsqueeze(1) + torch.einsum("kj,ajx,ajy->akxy", P, wc, c)
    F_P = F_u.unsqueeze(1) - torch.einsum("kj,ajx->akx", P, wc * d.unsqueeze(-1))
    rep = lambda t: t.unsqueeze(1).expand(A, K, *t.shape[1:])  # noqa: E731
    sol = solve_qp(H_P, F_P, rep(Gh), rep(hh), rep(lbh), rep(ubh), method=method, validate=False)
    u = sol.x  # [A, K, nu]
    excess = (torch.einsum("akx,ajx->akj", u, c) - d.unsqueeze(1)).clamp(min=0.0)
    cost = (0.5 * torch.einsum("akx,axy,aky->ak", u, H_u, u) + torch.einsum("akx,ax->ak", u, F_u)
            + 0.5 * (w.unsqueeze(1) * excess * excess).sum(-1))
    best = torch.where(sol.status == QPStatus.OPTIMAL, cost.detach(), torch.inf).argmin(1)  # none: 0
    pick = lambda t: t.gather(1, best.view(A, 1, 1).expand(A, 1, t.shape[2])).squeeze(1)  # noqa: E731
    z = torch.cat([pick(u), pick(excess)], -1).to(dtype)
    return z, sol.status.gather(1, best.unsqueeze(1)).squeeze(1)
