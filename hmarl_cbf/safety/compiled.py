"""Compiled (numba) CBF / CLF rows for rollouts: numpy in, numpy out, no autograd.

At an env step's batch sizes (tens of agents) the torch rows cost their per-operation
overhead, not arithmetic. Where a barrier family, CLF and dynamics model offer a compiled
form, the safety layer's rollout path (CPU, no gradient) builds the whole QP here and hands
it to the compiled solver (:func:`~hmarl_cbf.qp.active_set.solve_relaxable`) without a torch
operation in between. Each kernel repeats the math of the torch closed form it stands for
(:mod:`.barriers`, :mod:`.clf`, :mod:`.dynamics`) and is tested against it; anything without
a compiled form keeps the torch rows.

Contracts (``A`` agents, ``K`` slots; float64 arrays, C-contiguous):

- barrier rows ``rows(x [A, nx], y [A, K, ny] | [A, ny] | None, gains [A, K, rd],
  mask [A, K]) -> G [A, K, nu], h [A, K], b [A, K]``; masked slots get ``G = 0, h = b = +inf``;
- CLF gradient ``grad(x [A, nx], target [A, td]) -> V [A], ∇V [A, nx]``;
- dynamics ``f_g(x [A, nx]) -> f [A, nx], g [A, nx, nu]``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_jit = njit(cache=True, nogil=True)


# ---------------------------------------------------------------- Frenet bicycle
@_jit
def frenet_f_g(x, wheelbase):
    """Drift and control matrix of :class:`~.dynamics.FrenetBicycle` ``[p, d, ψ, v, κ]``."""
    A = x.shape[0]
    f, g = np.zeros((A, 5)), np.zeros((A, 5, 2))
    for a in range(A):
        d, psi, v, kappa = x[a, 1], x[a, 2], x[a, 3], x[a, 4]
        p_dot = v * math.cos(psi) / (1.0 - d * kappa)
        f[a, 0], f[a, 1], f[a, 2] = p_dot, v * math.sin(psi), -kappa * p_dot
        g[a, 2, 0], g[a, 3, 1] = v / wheelbase, 1.0
    return f, g


@_jit
def frenet_ellipse_rows(x, y, gains, mask, long_margin, lat_margin, q, wheelbase):
    """HOCBF rows of :func:`~.barriers.frenet_ellipse_distance` for the Frenet bicycle
    (linear class-K): ``b = (Δp/A)^q + (Δd/C)^q − 1``, see its docstring for the terms."""
    A, K = mask.shape
    G, h, b = np.zeros((A, K, 2)), np.full((A, K), np.inf), np.full((A, K), np.inf)
    corner = 2.0 ** (1.0 / q)
    for a in range(A):
        p, d, psi, v, kappa = x[a, 0], x[a, 1], x[a, 2], x[a, 3], x[a, 4]
        cos, sin = math.cos(psi), math.sin(psi)
        s = 1.0 - d * kappa
        p_dot, d_dot = v * cos / s, v * sin
        p_dd0 = v * sin * kappa * p_dot / s + v * cos * kappa * d_dot / (s * s)
        d_dd0 = -v * cos * kappa * p_dot
        vv_l = v * v / wheelbase
        for k in range(K):
            if not mask[a, k]:
                continue
            ax, cx = corner * y[a, k, 4] + long_margin, corner * y[a, k, 5] + lat_margin
            X, Y = (p - y[a, k, 0]) / ax, (d - y[a, k, 1]) / cx
            bk = X**q + Y**q - 1.0
            b_p, b_d = q * X ** (q - 1) / ax, q * Y ** (q - 1) / cx
            b_pp, b_dd = q * (q - 1) * X ** (q - 2) / (ax * ax), q * (q - 1) * Y ** (q - 2) / (cx * cx)
            dpd, ddd = p_dot - y[a, k, 2], d_dot - y[a, k, 3]
            bdot = b_p * dpd + b_d * ddd
            lf = b_pp * dpd * dpd + b_dd * ddd * ddd + b_p * p_dd0 + b_d * d_dd0
            k1, k2 = gains[a, k, 0], gains[a, k, 1]
            G[a, k, 0] = -(b_p * (-vv_l * sin / s) + b_d * vv_l * cos)
            G[a, k, 1] = -(b_p * cos / s + b_d * sin)
            h[a, k] = lf + k1 * bdot + k2 * (bdot + k1 * bk)
            b[a, k] = bk
    return G, h, b


@_jit
def frenet_corridor_rows(x, bounds, gains, mask, wheelbase):
    """HOCBF rows of :func:`~.barriers.corridor` on ``d`` (index 1) for the Frenet bicycle:
    ``b = [hi − d, d − lo]`` with ``bounds [A, 2] = (lo, hi)``, ``b̈ = ∓(a sinψ + v cosψ ψ̇)``."""
    A, K = mask.shape
    G, h, b = np.zeros((A, K, 2)), np.full((A, K), np.inf), np.full((A, K), np.inf)
    for a in range(A):
        d, psi, v, kappa = x[a, 1], x[a, 2], x[a, 3], x[a, 4]
        cos, sin = math.cos(psi), math.sin(psi)
        p_dot, d_dot = v * cos / (1.0 - d * kappa), v * sin
        for k in range(2):
            if not mask[a, k]:
                continue
            sign = -1.0 if k == 0 else 1.0  # upper, lower
            bk = bounds[a, 1] - d if k == 0 else d - bounds[a, 0]
            bdot, lf = sign * d_dot, -sign * v * cos * kappa * p_dot
            k1, k2 = gains[a, k, 0], gains[a, k, 1]
            G[a, k, 0], G[a, k, 1] = -sign * v * v * cos / wheelbase, -sign * sin
            h[a, k] = lf + k1 * bdot + k2 * (bdot + k1 * bk)
            b[a, k] = bk
    return G, h, b


# ---------------------------------------------------------------- CLFs
@_jit
def state_tracking_grad(x, target, idx):
    """``V = ½ ‖x[idx] − target‖²`` and its gradient (:func:`~.clf.state_tracking`)."""
    A, nx = x.shape
    V, dv = np.zeros(A), np.zeros((A, nx))
    for a in range(A):
        for j in range(idx.shape[0]):
            e = x[a, idx[j]] - target[a, j]
            V[a] += 0.5 * e * e
            dv[a, idx[j]] = e
    return V, dv


@_jit
def lateral_heading_grad(x, target, gain, max_heading):
    """``V = ½ (ψ − ψ_max tanh(k (d_T − d) / ψ_max))²`` and its gradient
    (:func:`~.clf.lateral_heading_tracking`)."""
    A, nx = x.shape
    V, dv = np.zeros(A), np.zeros((A, nx))
    for a in range(A):
        t = math.tanh(gain * (target[a, 0] - x[a, 1]) / max_heading)
        e = x[a, 2] - max_heading * t
        V[a] = 0.5 * e * e
        dv[a, 1], dv[a, 2] = e * gain * (1.0 - t * t), e
    return V, dv


@_jit
def clf_rows(V, dv, f, g, rate):
    """``lg = ∇V·g [A, nu]`` and ``rhs = −(∇V·f + rate V) [A]`` of the row ``lg·u − e ≤ rhs``."""
    A, nx, nu = g.shape
    lg, rhs = np.zeros((A, nu)), np.zeros(A)
    for a in range(A):
        lf = 0.0
        for i in range(nx):
            lf += dv[a, i] * f[a, i]
            for c in range(nu):
                lg[a, c] += dv[a, i] * g[a, i, c]
        rhs[a] = -(lf + rate[a] * V[a])
    return lg, rhs
