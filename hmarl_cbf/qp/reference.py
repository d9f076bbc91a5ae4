"""The reference QP solve (tests and benchmarks; needs the ``test`` extra): Clarabel, called
directly at tight tolerances, then the exact KKT solve of the active set it finds (polish), good
to about 1e-15. Slow, sequential, one problem at a time, float64 numpy."""

from __future__ import annotations

import numpy as np
import torch

#: Status codes of :func:`solve_reference_rows`.
SOLVED, INFEASIBLE, OTHER = 0, 1, 2


def polish(H: np.ndarray, F: np.ndarray, G: np.ndarray, h: np.ndarray, x: np.ndarray, z: np.ndarray):
    """Solve the KKT system of the active set ``{z > slack}``; returns ``x, lam, polished``.

    Shapes: ``H [n,n], F [n], G [M,n], h [M], x [n], z [M]``. Keeps the inputs when the polished
    point is not primal / dual feasible or moved more than 1e-6.
    """
    n = H.shape[0]
    act = z > h - G @ x
    k = int(act.sum())
    if k > n:
        return x, z, False
    Ga = G[act]
    K = np.zeros((n + k, n + k))
    K[:n, :n], K[:n, n:], K[n:, :n] = H, Ga.T, Ga
    try:
        sol = np.linalg.solve(K, np.concatenate([-F, h[act]]))
    except np.linalg.LinAlgError:
        return x, z, False
    xp, lam_a = sol[:n], sol[n:]
    tol = 1e-9 * (1.0 + np.abs(h).max(initial=0.0))
    if not (lam_a.min(initial=0.0) >= -1e-9 and (G @ xp - h).max(initial=-np.inf) <= tol
            and np.abs(xp - x).max() <= 1e-6):
        return x, z, False
    lam = np.zeros_like(z)
    lam[act] = lam_a
    return xp, lam, True


def solve_reference_rows(H: np.ndarray, F: np.ndarray, G: np.ndarray, h: np.ndarray):
    """``min ½xᵀHx + Fᵀx s.t. G x ≤ h`` (bounds as rows, every ``h`` finite) for one problem.

    Returns ``status`` (:data:`SOLVED`, :data:`INFEASIBLE` or :data:`OTHER`), ``x [n]``,
    ``lam [M]`` (NaN unless solved) and ``polished``.
    """
    import clarabel
    import scipy.sparse as sp

    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = settings.tol_gap_rel = 1e-12
    settings.tol_feas = 1e-12
    settings.tol_ktratio = 1e-10
    settings.max_iter = 400
    H = 0.5 * (H + H.T)
    if G.shape[0] == 0:  # no rows: the unconstrained minimiser
        return SOLVED, np.linalg.solve(H, -F), np.zeros(0), True
    solver = clarabel.DefaultSolver(sp.csc_matrix(np.triu(H)), F, sp.csc_matrix(G), h,
                                    [clarabel.NonnegativeConeT(G.shape[0])], settings)
    res = solver.solve()
    status = str(res.status)
    n, M = H.shape[0], G.shape[0]
    if status not in ("Solved", "AlmostSolved"):
        code = INFEASIBLE if "PrimalInfeasible" in status else OTHER
        return code, np.full(n, np.nan), np.full(M, np.nan), False
    x, lam, polished = polish(H, F, G, h, np.asarray(res.x), np.asarray(res.z))
    return SOLVED, x, lam, polished


def solve_reference(H, F, G, h, lb=None, ub=None) -> tuple[str, np.ndarray | None]:
    """Solve ``min ½xᵀHx + Fᵀx  s.t.  Gx ≤ h, lb ≤ x ≤ ub`` for one problem.

    Arguments are arrays / tensors of one problem (``H [n,n]``, ``F [n]``, ``G [m,n]``, ``h [m]``
    (``+inf``: row unused), bounds ``[n]``, scalars or ``None``). Returns ``("optimal", x)`` or
    ``("infeasible", None)``; raises ``RuntimeError`` when the solver settles neither.
    """
    def arr(v):
        return v.detach().cpu().double().numpy() if isinstance(v, torch.Tensor) else v

    H, F, G, h = (np.asarray(arr(v), np.float64) for v in (H, F, G, h))
    n = H.shape[0]
    rows, rhs = [G[np.isfinite(h)]], [h[np.isfinite(h)]]
    for bound, sign in ((ub, 1.0), (lb, -1.0)):
        if bound is not None:
            b = np.broadcast_to(np.asarray(arr(bound), np.float64), (n,))
            keep = np.isfinite(b)
            rows.append(sign * np.eye(n)[keep])
            rhs.append(sign * b[keep])
    code, x, _, _ = solve_reference_rows(H, F, np.concatenate(rows).reshape(-1, n), np.concatenate(rhs))
    if code == INFEASIBLE:
        return "infeasible", None
    if code != SOLVED:
        raise RuntimeError("reference solver settled neither optimality nor infeasibility")
    return "optimal", x
