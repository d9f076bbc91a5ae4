"""Reference solve of one QP with cvxpy + Clarabel (tests and benchmarks; needs the
``test`` extra). Slow, sequential, high accuracy."""

from __future__ import annotations

import numpy as np
import torch


def solve_reference(H, F, G, h, lb=None, ub=None) -> tuple[str, np.ndarray | None]:
    """Solve ``min ½xᵀHx + Fᵀx  s.t.  Gx ≤ h, lb ≤ x ≤ ub`` for one problem.

    Arguments are arrays/tensors of one problem (``H [n,n]``, ``F [n]``, ``G [m,n]``,
    ``h [m]``, bounds ``[n]`` or scalars). Returns ``("optimal", x)`` or ``("infeasible", None)``.
    """
    import cvxpy as cp

    def arr(v):
        return v.detach().cpu().double().numpy() if isinstance(v, torch.Tensor) else v

    H, F, G, h, lb, ub = (arr(v) for v in (H, F, G, h, lb, ub))
    H = 0.5 * (H + H.T)
    x = cp.Variable(H.shape[0])
    finite = np.isfinite(h)
    cons = [G[finite] @ x <= h[finite]] if finite.any() else []
    if lb is not None:
        lb = np.broadcast_to(lb, x.shape)
        cons += [x[i] >= lb[i] for i in range(x.shape[0]) if np.isfinite(lb[i])]
    if ub is not None:
        ub = np.broadcast_to(ub, x.shape)
        cons += [x[i] <= ub[i] for i in range(x.shape[0]) if np.isfinite(ub[i])]
    prob = cp.Problem(cp.Minimize(0.5 * cp.quad_form(x, cp.psd_wrap(H)) + F @ x), cons)
    prob.solve(solver="CLARABEL", tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
    if prob.status in ("infeasible", "infeasible_inaccurate"):
        return "infeasible", None
    if prob.status not in ("optimal", "optimal_inaccurate"):
        raise RuntimeError(f"reference solver failed with status {prob.status}")
    return "optimal", np.asarray(x.value)
