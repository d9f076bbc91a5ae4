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


@_jit
def _empty_rows(A, K):
    """``G [A, K, 2] = 0``, ``h, b [A, K] = +inf``: every slot masked until a kernel fills it."""
    return np.zeros((A, K, 2)), np.full((A, K), np.inf), np.full((A, K), np.inf)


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
def frenet_ellipse_rows(x, y, gains, mask, long_margin, lat_margin, q, f_p, f_d, wheelbase):
    """HOCBF rows of :func:`~.barriers.frenet_ellipse_distance` for the Frenet bicycle
    (linear class-K): ``b = (Δp/A)^q + (Δd/C)^q − 1`` with ``A = f_p a + m_p``, ``C = f_d c +
    m_d`` (:func:`~.barriers.corner_factors`), see its docstring for the terms."""
    A, K = mask.shape
    G, h, b = _empty_rows(A, K)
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
            ax, cx = f_p * y[a, k, 4] + long_margin, f_d * y[a, k, 5] + lat_margin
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
    G, h, b = _empty_rows(A, K)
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


@_jit
def frenet_path_corridor_rows(x, bounds, gains, mask, recovery, wheelbase):
    """Rows of :func:`~.barriers.frenet_path_corridor`: ``b = [hi − d, d − lo]`` with ``bounds
    [A, 2] = (lo, hi)``, second order along the path (``d'' = m² ω / (L cos³ψ) − κ m (tan²ψ + sec²ψ)``),
    the last term saturated at ``b = −recovery``."""
    A, K = mask.shape
    G, h, b = _empty_rows(A, K)
    for a in range(A):
        d, psi, kappa = x[a, 1], x[a, 2], x[a, 4]
        m, cos, tan = 1.0 - d * kappa, math.cos(psi), math.tan(psi)
        d1, free, gain = m * tan, -kappa * m * (tan * tan + 1.0 / (cos * cos)), m * m / (wheelbase * cos ** 3)
        for k in range(2):
            if not mask[a, k]:
                continue
            sign = 1.0 if k == 0 else -1.0  # upper, lower
            bk = bounds[a, 1] - d if k == 0 else d - bounds[a, 0]
            k1, k2 = gains[a, k, 0], gains[a, k, 1]
            G[a, k, 0] = sign * gain
            h[a, k] = -sign * free - sign * (k1 + k2) * d1 + k1 * k2 * max(bk, -recovery)
            b[a, k] = bk
    return G, h, b


@_jit
def frenet_heading_rows(x, offset, steer, gains, mask, limit, recovery, steer_share, wheelbase):
    """Rows of :func:`~.barriers.frenet_heading_limit` (relative degree 1, linear class-K per
    metre, saturated): ``θ = ψ − offset``, ``b = [limit − θ, θ + limit]``,
    ``±(v/L) ω ≤ α |v| max(b, −recovery) ± κ ṗ``; a row with ``b < 0`` asks for at most
    ``steer_share · steer`` of steering (``steer = inf``: uncapped)."""
    A, K = mask.shape
    G, h, b = _empty_rows(A, K)
    for a in range(A):
        d, psi, v, kappa = x[a, 1], x[a, 2], x[a, 3], x[a, 4]
        theta = psi - offset[a]
        p_dot = v * math.cos(psi) / (1.0 - d * kappa)
        floor = -steer_share * abs(v) / wheelbase * steer[a]
        for k in range(2):
            if not mask[a, k]:
                continue
            sign = 1.0 if k == 0 else -1.0
            bk = limit - theta if k == 0 else theta + limit
            G[a, k, 0] = sign * v / wheelbase
            h[a, k] = gains[a, k, 0] * abs(v) * max(bk, -recovery) + sign * kappa * p_dot
            if bk < 0.0 and h[a, k] < floor:
                h[a, k] = floor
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
def lateral_heading_grad(x, target, gain, max_heading, scale):
    """``V = ½ ((ψ − ψ_max tanh(k (d_T − d) / ψ_max)) / σ)²`` and its gradient
    (:func:`~.clf.lateral_heading_tracking`); ``k = target[:, 1]`` where the target has two
    columns, else ``gain``."""
    A, nx = x.shape
    V, dv = np.zeros(A), np.zeros((A, nx))
    for a in range(A):
        k = target[a, 1] if target.shape[1] > 1 else gain
        t = math.tanh(k * (target[a, 0] - x[a, 1]) / max_heading)
        e = (x[a, 2] - max_heading * t) / scale
        V[a] = 0.5 * e * e
        dv[a, 1], dv[a, 2] = e * k * (1.0 - t * t) / scale, e / scale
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


# ---------------------------------------------------------------- double integrator
@_jit
def double_integrator_f_g(x, accel_gain):
    """:class:`~.dynamics.DoubleIntegrator` ``[px, py, vx, vy]``: ``f = [v, 0]``, ``g = [0; gain·I]``."""
    A = x.shape[0]
    f, g = np.zeros((A, 4)), np.zeros((A, 4, 2))
    for a in range(A):
        f[a, 0], f[a, 1] = x[a, 2], x[a, 3]
        g[a, 2, 0], g[a, 3, 1] = accel_gain, accel_gain
    return f, g


@_jit
def double_integrator_distance_rows(x, y, radius, moving, gains, mask, accel_gain, dt):
    """HOCBF rows of ``b = ‖p − q‖² − R²`` (``radius [A, K]``) for the double integrator, exact
    for the Euler-discretised system when ``dt > 0`` (``barriers._double_integrator_distance_rows``);
    the other object moves at ``y[..., 2:4]`` when ``moving``, else it is static."""
    A, K = mask.shape
    G, h, b = _empty_rows(A, K)
    for a in range(A):
        for k in range(K):
            if not mask[a, k]:
                continue
            dpx, dpy = x[a, 0] - y[a, k, 0], x[a, 1] - y[a, k, 1]
            dvx, dvy = x[a, 2], x[a, 3]
            if moving:
                dvx, dvy = dvx - y[a, k, 2], dvy - y[a, k, 3]
            bk = dpx * dpx + dpy * dpy - radius[a, k] * radius[a, k]
            bdot = 2.0 * (dpx * dvx + dpy * dvy)
            dv2 = dvx * dvx + dvy * dvy
            k1, k2 = gains[a, k, 0], gains[a, k, 1]
            G[a, k, 0] = -2.0 * accel_gain * (dpx + dt * dvx)
            G[a, k, 1] = -2.0 * accel_gain * (dpy + dt * dvy)
            h[a, k] = 2.0 * dv2 + k1 * bdot + k2 * (bdot + k1 * bk) + k1 * dt * dv2
            b[a, k] = bk
    return G, h, b


@_jit
def double_integrator_halfspace_rows(x, y, margin, gains, mask, accel_gain):
    """HOCBF rows of ``b = n·p − o − margin`` (``y = [nx, ny, o]``, ``margin [A]``)."""
    A, K = mask.shape
    G, h, b = _empty_rows(A, K)
    for a in range(A):
        for k in range(K):
            if not mask[a, k]:
                continue
            nx, ny = y[a, k, 0], y[a, k, 1]
            bk = nx * x[a, 0] + ny * x[a, 1] - y[a, k, 2] - margin[a]
            bdot = nx * x[a, 2] + ny * x[a, 3]
            k1, k2 = gains[a, k, 0], gains[a, k, 1]
            G[a, k, 0], G[a, k, 1] = -accel_gain * nx, -accel_gain * ny
            h[a, k] = k1 * bdot + k2 * (bdot + k1 * bk)
            b[a, k] = bk
    return G, h, b


@_jit
def double_integrator_corridor_rows(x, bounds, index, gains, mask, accel_gain):
    """HOCBF rows of :func:`~.barriers.corridor` on position ``index``: ``b = [hi − x_k, x_k − lo]``
    (``bounds [A, 2] = (lo, hi)``), ``b̈ = ∓ gain·u_k``."""
    A, K = mask.shape
    G, h, b = _empty_rows(A, K)
    for a in range(A):
        v = x[a, 2 + index]
        for k in range(2):
            if not mask[a, k]:
                continue
            sign = -1.0 if k == 0 else 1.0  # upper, lower
            bk = bounds[a, 1] - x[a, index] if k == 0 else x[a, index] - bounds[a, 0]
            k1, k2 = gains[a, k, 0], gains[a, k, 1]
            G[a, k, index] = -sign * accel_gain
            h[a, k] = k1 * sign * v + k2 * (sign * v + k1 * bk)
            b[a, k] = bk
    return G, h, b


# ---------------------------------------------------------------- DGPPO's bicycle
@_jit
def bicycle_f_g(x, turn_gain, accel_gain):
    """:class:`~.dynamics.UnicycleBicycle` ``[px, py, cosθ, sinθ, v]``."""
    A = x.shape[0]
    f, g = np.zeros((A, 5)), np.zeros((A, 5, 2))
    for a in range(A):
        c, s, v = x[a, 2], x[a, 3], x[a, 4]
        f[a, 0], f[a, 1] = v * c, v * s
        g[a, 2, 0], g[a, 3, 0], g[a, 4, 1] = -turn_gain * v * s, turn_gain * v * c, accel_gain
    return f, g


@_jit
def _bicycle_row(wx, wy, curvature, bdot, bk, c, s, v, k1, k2, turn_gain, accel_gain):
    """``(G₀, G₁, h)`` of a barrier of the bicycle's position with ``∇_p b = w`` (``barriers._bicycle_rows``)."""
    lg0 = turn_gain * v * v * (-wx * s + wy * c)
    lg1 = accel_gain * (wx * c + wy * s)
    return -lg0, -lg1, curvature + k1 * bdot + k2 * (bdot + k1 * bk)


@_jit
def bicycle_distance_rows(x, y, radius, gains, mask, turn_gain, accel_gain):
    """HOCBF rows of ``b = ‖p − q‖² − R²`` between bicycles (neighbours ``y = [px, py, cosθ,
    sinθ, v]`` coast along their heading)."""
    A, K = mask.shape
    G, h, b = _empty_rows(A, K)
    for a in range(A):
        c, s, v = x[a, 2], x[a, 3], x[a, 4]
        for k in range(K):
            if not mask[a, k]:
                continue
            dpx, dpy = x[a, 0] - y[a, k, 0], x[a, 1] - y[a, k, 1]
            dvx, dvy = v * c - y[a, k, 4] * y[a, k, 2], v * s - y[a, k, 4] * y[a, k, 3]
            bk = dpx * dpx + dpy * dpy - radius[a, k] * radius[a, k]
            bdot = 2.0 * (dpx * dvx + dpy * dvy)
            G[a, k, 0], G[a, k, 1], h[a, k] = _bicycle_row(2.0 * dpx, 2.0 * dpy, 2.0 * (dvx * dvx + dvy * dvy), bdot,
                                                           bk, c, s, v, gains[a, k, 0], gains[a, k, 1], turn_gain,
                                                           accel_gain)
            b[a, k] = bk
    return G, h, b


@_jit
def bicycle_halfspace_rows(x, y, margin, gains, mask, turn_gain, accel_gain):
    """HOCBF rows of ``b = n·p − o − margin`` for the bicycle (``y = [nx, ny, o]``)."""
    A, K = mask.shape
    G, h, b = _empty_rows(A, K)
    for a in range(A):
        c, s, v = x[a, 2], x[a, 3], x[a, 4]
        for k in range(K):
            if not mask[a, k]:
                continue
            nx, ny = y[a, k, 0], y[a, k, 1]
            bk = nx * x[a, 0] + ny * x[a, 1] - y[a, k, 2] - margin[a]
            G[a, k, 0], G[a, k, 1], h[a, k] = _bicycle_row(nx, ny, 0.0, v * (nx * c + ny * s), bk, c, s, v,
                                                           gains[a, k, 0], gains[a, k, 1], turn_gain, accel_gain)
            b[a, k] = bk
    return G, h, b


@_jit
def bicycle_corridor_rows(x, bounds, index, gains, mask, turn_gain, accel_gain):
    """HOCBF rows of :func:`~.barriers.corridor` on position ``index`` for the bicycle."""
    A, K = mask.shape
    G, h, b = _empty_rows(A, K)
    for a in range(A):
        c, s, v = x[a, 2], x[a, 3], x[a, 4]
        vk = v * x[a, 2 + index]
        for k in range(2):
            if not mask[a, k]:
                continue
            sign = -1.0 if k == 0 else 1.0  # upper, lower
            bk = bounds[a, 1] - x[a, index] if k == 0 else x[a, index] - bounds[a, 0]
            wx, wy = (sign, 0.0) if index == 0 else (0.0, sign)
            G[a, k, 0], G[a, k, 1], h[a, k] = _bicycle_row(wx, wy, 0.0, sign * vk, bk, c, s, v, gains[a, k, 0],
                                                           gains[a, k, 1], turn_gain, accel_gain)
            b[a, k] = bk
    return G, h, b


@_jit
def velocity_vector_bicycle_grad(x, target):
    """``V = ½ ‖v [cosθ, sinθ] − v_des‖²`` and its gradient (:func:`~.clf.velocity_vector_tracking_bicycle`)."""
    A, nx = x.shape
    V, dv = np.zeros(A), np.zeros((A, nx))
    for a in range(A):
        c, s, v = x[a, 2], x[a, 3], x[a, 4]
        ex, ey = v * c - target[a, 0], v * s - target[a, 1]
        V[a] = 0.5 * (ex * ex + ey * ey)
        dv[a, 2], dv[a, 3], dv[a, 4] = ex * v, ey * v, ex * c + ey * s
    return V, dv
