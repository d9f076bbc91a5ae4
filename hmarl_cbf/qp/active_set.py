"""Compiled dual active-set solver (Goldfarb–Idnani) on the CPU.

The torch solvers (:mod:`.planar`, :mod:`.enumeration`, :mod:`.interior_point`) are
vectorised over the batch; at the batch sizes of an env step (tens of agents) their time is
the per-operation overhead of eager torch, not arithmetic. On the CPU,
:func:`~hmarl_cbf.qp.solve_qp` (``method="auto"``) sends the problems here instead: one
numba-compiled loop over the problems, each solved by the dual method of Goldfarb & Idnani
(1983) on the stacked rows ``Ḡ a ≤ h̄``:

1. start at the unconstrained minimiser ``a = −H⁻¹F`` with no active rows;
2. pick the most violated row ``p`` (relative violation above ``tol``; none: optimal);
3. raise its multiplier along the direction that keeps the active rows tight
   (``z = −H⁻¹(Ḡ_pᵀ + Ḡ_Aᵀ r)``, ``Ḡ_A z = 0``): a *full* step makes ``p`` tight and active, a
   *partial* step stops where an active multiplier reaches zero and drops that row;
4. if ``Ḡ_p`` depends on the active rows and no active multiplier can shrink, the dual is
   unbounded: the problem is infeasible.

Every iterate is dual feasible (multipliers ≥ 0, stationarity exact), so the first
primal-feasible one is optimal; the final active set's full KKT system is then solved (LU,
one refinement step) and the point verified. Active rows stay linearly independent, so at
most ``n`` are active. The solver itself has no gradient: :func:`~hmarl_cbf.qp.solve_qp`
differentiates the active set it returns with the same implicit backward as the torch
methods. Broken problems (non-finite data, ``H`` not positive definite) get status
``NUMERICAL``.
"""

from __future__ import annotations

import math

import numpy as np
import torch

try:
    import numba
except ImportError:  # pragma: no cover - numba is a core dependency; a platform without it uses torch
    numba = None

from .status import QPStatus

OPTIMAL, INFEASIBLE, MAX_ITER, NUMERICAL = (int(s) for s in QPStatus)
#: ``Ḡ_p`` counts as dependent on the active rows when the step ``z`` it gives is below this
#: fraction of the terms it is summed from (its rounding error is ~1e-16 of them).
DEPENDENT = 1e-10
#: An ``OPTIMAL`` point violates no row by more than this (relative); else ``NUMERICAL``.
VERIFY = 1e-6


def available() -> bool:
    """Whether the compiled solver can run (numba importable)."""
    return numba is not None


def _jit(fn):
    return numba.njit(cache=True, nogil=True)(fn) if numba is not None else fn


def _float64(*tensors) -> list[np.ndarray]:
    """Contiguous float64 numpy copies (or views) of CPU tensors; a clear error without numba."""
    if numba is None:
        raise RuntimeError("the compiled QP solver needs numba: pip install numba")
    return [np.ascontiguousarray(t.detach().to(torch.float64).numpy()) for t in tensors]


@_jit
def _cholesky(A, L, n) -> bool:
    """Lower ``L`` with ``L Lᵀ = A`` (``n × n`` leading block); False if ``A`` is not PD."""
    for j in range(n):
        s = A[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:  # also NaN
            return False
        L[j, j] = math.sqrt(s)
        for i in range(j + 1, n):
            t = A[i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t / L[j, j]
        for i in range(j):
            L[i, j] = 0.0
    return True


@_jit
def _chol_solve(L, b, out, n) -> None:
    """``out = (L Lᵀ)⁻¹ b`` for the leading ``n × n`` block of ``L``."""
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= L[i, k] * out[k]
        out[i] = s / L[i, i]
    for i in range(n - 1, -1, -1):
        s = out[i]
        for k in range(i + 1, n):
            s -= L[k, i] * out[k]
        out[i] = s / L[i, i]


@_jit
def _direction(Hinv, G, act, q, p, S, Ls, rhs, r, d, z, n) -> float:
    """Step of raising row ``p``'s multiplier: ``z [n]`` (primal) and ``r [q]`` (change of the
    active multipliers) with ``H z + Ḡ_Aᵀ r = −Ḡ_pᵀ``, ``Ḡ_A z = 0``. Returns the magnitude of
    the terms of ``z`` (``z`` below :data:`DEPENDENT` times it is zero), −1 if ``S`` is singular."""
    for i in range(n):  # d = H⁻¹ Ḡ_pᵀ
        s = 0.0
        for k in range(n):
            s += Hinv[i, k] * G[p, k]
        d[i] = s
    if q:
        for a in range(q):  # S = Ḡ_A H⁻¹ Ḡ_Aᵀ, rhs = −Ḡ_A d
            ra = act[a]
            s = 0.0
            for k in range(n):
                s += G[ra, k] * d[k]
            rhs[a] = -s
            for b in range(a + 1):
                rb = act[b]
                s = 0.0
                for i in range(n):
                    gi = G[ra, i]
                    if gi != 0.0:
                        for k in range(n):
                            s += gi * Hinv[i, k] * G[rb, k]
                S[a, b] = s
                S[b, a] = s
        if not _cholesky(S, Ls, q):
            return -1.0
        _chol_solve(Ls, rhs, r, q)
    zscale = 0.0  # magnitude of the terms summed into z: its rounding error is ~eps times this
    for i in range(n):  # z = −(d + H⁻¹ Ḡ_Aᵀ r)
        s, mag = d[i], abs(d[i])
        for a in range(q):
            ra = act[a]
            for k in range(n):
                term = Hinv[i, k] * G[ra, k] * r[a]
                s += term
                mag += abs(term)
        z[i] = -s
        zscale = max(zscale, mag)
    return zscale


@_jit
def _row_violation(G, h, x, i, n) -> float:
    """Relative violation ``(Ḡ_i x − h_i) / (1 + |h_i| + Σ_k |Ḡ_ik x_k|)`` of row ``i``."""
    s, scale = -h[i], 1.0 + abs(h[i])
    for k in range(n):
        gx = G[i, k] * x[k]
        s += gx
        scale += abs(gx)
    return s / scale


@_jit
def _violation(G, h, x, n, M) -> float:
    """Largest :func:`_row_violation` over the used rows."""
    worst = -math.inf
    for i in range(M):
        if h[i] != math.inf:
            worst = max(worst, _row_violation(G, h, x, i, n))
    return worst


@_jit
def _lu_solve(K, piv, b, out, m) -> None:
    """``out = K⁻¹ b`` from the in-place LU factors of :func:`_kkt_solve`."""
    for i in range(m):
        out[i] = b[piv[i]]
    for i in range(m):
        for k in range(i):
            out[i] -= K[i, k] * out[k]
    for i in range(m - 1, -1, -1):
        for k in range(i + 1, m):
            out[i] -= K[i, k] * out[k]
        out[i] /= K[i, i]


@_jit
def _kkt_solve(H, F, G, h, act, q, n, K, Kc, piv, kb, ks, kr) -> bool:
    """``ks = [x; λ_A]`` of ``[[H, Ḡ_Aᵀ], [Ḡ_A, 0]] [x; λ] = [−F; h_A]`` by LU with partial
    pivoting and one step of iterative refinement; False if a pivot vanishes."""
    m = n + q
    for i in range(m):
        for k in range(m):
            v = 0.0
            if i < n and k < n:
                v = 0.5 * (H[i, k] + H[k, i])
            elif i < n:
                v = G[act[k - n], i]
            elif k < n:
                v = G[act[i - n], k]
            K[i, k] = v
            Kc[i, k] = v
        kb[i] = -F[i] if i < n else h[act[i - n]]
        piv[i] = i
    for j in range(m):  # Doolittle with row pivoting, in place
        p, best = j, abs(K[j, j])
        for i in range(j + 1, m):
            if abs(K[i, j]) > best:
                p, best = i, abs(K[i, j])
        if not best > 0.0:
            return False
        if p != j:
            for k in range(m):
                K[j, k], K[p, k] = K[p, k], K[j, k]
            piv[j], piv[p] = piv[p], piv[j]
        for i in range(j + 1, m):
            K[i, j] /= K[j, j]
            for k in range(j + 1, m):
                K[i, k] -= K[i, j] * K[j, k]
    _lu_solve(K, piv, kb, ks, m)
    for i in range(m):  # refinement: the residual of the first solve, solved again
        s = kb[i]
        for k in range(m):
            s -= Kc[i, k] * ks[k]
        kr[i] = s
    _lu_solve(K, piv, kr, kb, m)
    for i in range(m):
        ks[i] += kb[i]
    return True


@_jit
def _workspace(n, M):
    """Work arrays of :func:`_solve_one` for up to ``n`` variables and ``M`` rows (made once per batch)."""
    m = 2 * n  # the KKT system: n variables and at most n active rows
    return (np.empty((n, n)), np.empty((n, n)), np.empty((n, n)), np.empty((n + 1, n + 1)),
            np.empty((n + 1, n + 1)), np.empty(n + 1), np.empty(n + 1), np.empty(n), np.empty(n),
            np.empty(n + 1, np.int64), np.empty(n + 1), np.empty(n), np.empty(M, np.bool_),
            np.empty((m, m)), np.empty((m, m)), np.empty(m, np.int64), np.empty(m), np.empty(m), np.empty(m))


@_jit
def _solve_one(H, F, G, h, tol, max_iter, x, lam, work) -> int:
    """One problem: fills ``x [n]``, ``lam [M]`` and the active set ``act`` of ``work`` (−1
    padded); returns the status code."""
    Hs, L, Hinv, S, Ls, rhs, r, d, z, act, u, e, flag, K, Kc, piv, kb, ks, kr = work
    n, M = H.shape[0], G.shape[0]
    for i in range(M):
        lam[i] = 0.0
        flag[i] = False
    finite = True
    for i in range(n):
        finite = finite and math.isfinite(F[i])
        for k in range(n):
            finite = finite and math.isfinite(H[i, k])
            Hs[i, k] = 0.5 * (H[i, k] + H[k, i])
    for i in range(M):
        if h[i] == math.inf:
            continue
        finite = finite and not math.isnan(h[i]) and h[i] != -math.inf
        for k in range(n):
            finite = finite and math.isfinite(G[i, k])
    if not finite or not _cholesky(Hs, L, n):
        for i in range(n):
            x[i] = 0.0
        return NUMERICAL
    for j in range(n):  # H⁻¹, column by column
        for i in range(n):
            e[i] = 1.0 if i == j else 0.0
        _chol_solve(L, e, d, n)
        for i in range(n):
            Hinv[i, j] = d[i]
    for i in range(n):
        s = 0.0
        for k in range(n):
            s -= Hinv[i, k] * F[k]
        x[i] = s
    for i in range(n):  # e: the unconstrained minimiser from here on
        e[i] = x[i]
    q, it = 0, 0
    status = OPTIMAL
    while True:
        p, worst = -1, tol
        for i in range(M):  # most violated inactive row (relative to the row's magnitude)
            if h[i] == math.inf or flag[i]:
                continue
            v = _row_violation(G, h, x, i, n)
            if v > worst:
                p, worst = i, v
        if p < 0:
            break
        up = 0.0
        added = False
        while not added:
            it += 1
            if it > max_iter:
                status = MAX_ITER
                break
            zscale = _direction(Hinv, G, act, q, p, S, Ls, rhs, r, d, z, n)
            if zscale < 0.0:
                status = NUMERICAL
                break
            schur, znorm = 0.0, 0.0
            for k in range(n):
                schur -= G[p, k] * z[k]
                znorm = max(znorm, abs(z[k]))
            t1, block = math.inf, -1  # partial step: an active multiplier reaches zero
            for a in range(q):
                if r[a] < 0.0 and u[a] / -r[a] < t1:
                    t1, block = u[a] / -r[a], a
            t2 = math.inf  # full step: row p becomes tight
            if q < n and znorm > DEPENDENT * zscale and schur > 0.0:  # n active rows span every row
                viol = -h[p]
                for k in range(n):
                    viol += G[p, k] * x[k]
                t2 = max(viol, 0.0) / schur
            t = min(t1, t2)
            if t == math.inf:
                status = INFEASIBLE
                break
            if t2 < math.inf:
                for k in range(n):
                    x[k] += t * z[k]
            for a in range(q):
                u[a] += t * r[a]
            up += t
            if t2 <= t1:
                act[q], u[q], flag[p] = p, up, True
                q += 1
                added = True
            else:  # drop the blocking row, keep raising p
                flag[act[block]] = False
                for a in range(block, q - 1):
                    act[a], u[a] = act[a + 1], u[a + 1]
                q -= 1
        if status != OPTIMAL:
            break
    if status != OPTIMAL:  # (lam is still all zero: multipliers are written at the end)
        for i in range(n):
            x[i] = e[i]
        return status
    # polish: the final active set's full KKT system, LU + one refinement step (not the
    # normal equations Ḡ_A H⁻¹ Ḡ_Aᵀ, which square the conditioning of near-parallel rows)
    if q and _kkt_solve(H, F, G, h, act, q, n, K, Kc, piv, kb, ks, kr):
        for i in range(n):
            z[i] = ks[i]
        if _violation(G, h, z, n, M) <= max(_violation(G, h, x, n, M), tol):  # keep the better point
            for i in range(n):
                x[i] = z[i]
            for a in range(q):
                u[a] = max(ks[n + a], 0.0)
    if _violation(G, h, x, n, M) > VERIFY:  # rounding broke it (near-dependent rows): never a wrong OPTIMAL
        for i in range(n):
            x[i] = e[i]
        return NUMERICAL
    for a in range(q):
        lam[act[a]] = u[a]
    for a in range(q, act.shape[0]):  # act: the final active set, −1 padded
        act[a] = -1
    return OPTIMAL


@_jit
def _solve_batch(H, F, G, h, tol, max_iter, x, lam, status, idx) -> None:
    B, n, M = H.shape[0], H.shape[1], G.shape[1]
    work = _workspace(n, M)
    act = work[9]  # the final active set _solve_one leaves (see _workspace: act is the 10th array)
    for b in range(B):
        status[b] = _solve_one(H[b], F[b], G[b], h[b], tol, max_iter, x[b], lam[b], work)
        for a in range(n):
            idx[b, a] = act[a] if status[b] == OPTIMAL else -1


@_jit
def _stack_bounds(G, h, lb, ub, Gs, hs) -> None:
    """``Gs, hs`` = the rows ``[G; I; −I]``, ``[h; ub; −lb]`` (infinite bounds: unused rows)."""
    M, n = G.shape
    for i in range(M):
        hs[i] = h[i]
        for k in range(n):
            Gs[i, k] = G[i, k]
    for j in range(n):
        for k in range(n):
            Gs[M + j, k] = 1.0 if k == j else 0.0
            Gs[M + n + j, k] = -1.0 if k == j else 0.0
        hs[M + j] = ub[j]
        hs[M + n + j] = -lb[j]


@_jit
def _solve_relaxable_batch(H, F, G, h, lb, ub, relax, rho, tol, x, status, relaxed, sigma) -> None:
    B, n, M = H.shape[0], H.shape[1], G.shape[1]
    Mt = M + 2 * n
    Gs, hs, lam = np.empty((Mt, n)), np.empty(Mt), np.empty(Mt + 1)
    Hr, Fr = np.zeros((n + 1, n + 1)), np.zeros(n + 1)
    Gr, hr, xr = np.zeros((Mt + 1, n + 1)), np.empty(Mt + 1), np.empty(n + 1)
    work = _workspace(n + 1, Mt + 1)  # big enough for the relaxed problem too
    for b in range(B):
        _stack_bounds(G[b], h[b], lb[b], ub[b], Gs, hs)
        st = _solve_one(H[b], F[b], Gs, hs, tol, 10 * (n + Mt) + 10, x[b], lam, work)
        status[b], relaxed[b], sigma[b] = st, False, 0.0
        if st == OPTIMAL or rho <= 0.0:
            continue
        # every relaxable row softened by one shared slack σ ≥ 0 costing ½ ρ σ²
        for i in range(n):
            Fr[i] = F[b, i]
            for k in range(n):
                Hr[i, k] = H[b, i, k]
        Hr[n, n] = rho
        for i in range(Mt):
            hr[i] = hs[i]
            for k in range(n):
                Gr[i, k] = Gs[i, k]
            Gr[i, n] = -1.0 if i < M and relax[i] else 0.0
        Gr[Mt, n], hr[Mt] = -1.0, 0.0
        if _solve_one(Hr, Fr, Gr, hr, tol, 10 * (n + Mt) + 20, xr, lam, work) == OPTIMAL:
            for i in range(n):
                x[b, i] = xr[i]
            relaxed[b], sigma[b] = True, xr[n]


def solve_relaxable(H: np.ndarray, F: np.ndarray, G: np.ndarray, h: np.ndarray, lb: np.ndarray, ub: np.ndarray,
                    relax: np.ndarray, relax_weight: float, tol: float = 1e-9):
    """The safety layer's QPs with its infeasibility policy, in one compiled pass (rollouts: no gradient).

    Solves ``min ½ aᵀHa + Fᵀa  s.t.  G a ≤ h,  lb ≤ a ≤ ub``; where that fails, the same with
    the rows flagged in ``relax`` softened by one shared slack ``σ ≥ 0`` costing
    ``½ relax_weight σ²`` (``relax_weight ≤ 0``: no second solve).

    Args:
        H ``[B, n, n]``, F ``[B, n]``, G ``[B, M, n]``, h ``[B, M]`` (``+inf``: row unused),
        lb, ub ``[B, n]`` (``∓inf``: unbounded), relax ``[M]`` bool; C-contiguous float64
        numpy arrays (rollouts build them in numpy; see :mod:`hmarl_cbf.safety.compiled`).
    Returns numpy ``x [B, n]`` (the relaxed solution where ``relaxed``), ``status [B]`` of
    the hard QP (int8 :class:`QPStatus`), ``relaxed [B]`` bool and ``sigma [B]``. Where neither
    is solved ``x`` is the unconstrained minimiser (zero for broken data).
    """
    B, M, n = G.shape
    x, status = np.empty((B, n)), np.empty(B, np.int8)
    relaxed, sigma = np.empty(B, np.bool_), np.empty(B)
    _solve_relaxable_batch(H, F, G, h, lb, ub, np.ascontiguousarray(relax, dtype=np.bool_), float(relax_weight),
                           float(tol), x, status, relaxed, sigma)
    return x, status, relaxed, sigma


def solve_active_set(H: torch.Tensor, F: torch.Tensor, G: torch.Tensor, h: torch.Tensor, tol: float = 1e-9,
                     max_iter: int | None = None):
    """Solve ``min ½ aᵀHa + Fᵀa  s.t.  G a ≤ h`` for a flat batch (no autograd; :func:`~hmarl_cbf.qp.solve_qp`
    differentiates the returned active set).

    Args:
        H ``[B, n, n]``, F ``[B, n]``, G ``[B, M, n]``, h ``[B, M]`` (``+inf``: row unused),
        CPU tensors of any float dtype (solved in float64).
        tol: relative violation a row may keep at the solution.
        max_iter: cap on the solver's steps per problem (default ``10 (n + M) + 10``).

    Returns ``x [B, n]``, ``lam [B, M]`` (float64; zero off the active set), ``status [B]``
    (int8 :class:`QPStatus`) and ``idx [B, n]``: the optimal active set (linearly independent
    rows, ``−1`` padded; the KKT backward differentiates it). Unsolved problems get ``x`` = the
    unconstrained minimiser (``NUMERICAL``: zero), no multipliers and no rows.
    """
    Hn, Fn, Gn, hn = _float64(H, F, G, h)
    B, M, n = Gn.shape
    x, lam, status, idx = np.empty((B, n)), np.empty((B, M)), np.empty(B, np.int8), np.empty((B, n), np.int64)
    _solve_batch(Hn, Fn, Gn, hn, float(tol), int(max_iter or 10 * (n + M) + 10), x, lam, status, idx)
    return torch.from_numpy(x), torch.from_numpy(lam), torch.from_numpy(status), torch.from_numpy(idx)
