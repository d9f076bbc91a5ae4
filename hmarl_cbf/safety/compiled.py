"""Compiled (numba) kernels of the dynamics models and CLFs for rollouts: numpy in, numpy out,
no autograd. (The barrier families' kernels sit next to their torch rows, in :mod:`.barriers`.)

At an env step's batch sizes (tens of agents) the torch rows cost their per-operation
overhead, not arithmetic. Where every barrier family, CLF and the dynamics model have a kernel,
the safety layer's rollout path (CPU, no gradient) builds the whole QP with them
(:class:`~.assembly.CompiledBackend`) and hands it to the compiled solver without a torch
operation in between. Each kernel repeats the math of the torch form it stands for and is
tested against it; anything without a kernel keeps the torch rows.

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

#: Every kernel of the safety layer (here and in the barrier families' modules) is compiled this way.
jit = njit(cache=True, nogil=True)


@jit
def empty_rows(A, K):
    """``G [A, K, 2] = 0``, ``h, b [A, K] = +inf``: every slot masked until a kernel fills it."""
    return np.zeros((A, K, 2)), np.full((A, K), np.inf), np.full((A, K), np.inf)




@jit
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


@jit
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


@jit
def lateral_heading_grad(x, target, gain, max_heading, scale):
    """``V = ½ ((ψ − ψ_max tanh(k (d_T − d) / ψ_max)) / σ)²`` and its gradient
    (:func:`~.clf.lateral_heading_tracking`); ``k = target[:, 1]`` where the target has two
    columns or more, else ``gain``; ``σ = target[:, 2]`` where it has three, else ``scale``."""
    A, nx = x.shape
    V, dv = np.zeros(A), np.zeros((A, nx))
    for a in range(A):
        k = target[a, 1] if target.shape[1] > 1 else gain
        s = target[a, 2] if target.shape[1] > 2 else scale
        t = math.tanh(k * (target[a, 0] - x[a, 1]) / max_heading)
        e = (x[a, 2] - max_heading * t) / s
        V[a] = 0.5 * e * e
        dv[a, 1], dv[a, 2] = e * k * (1.0 - t * t) / s, e / s
    return V, dv


@jit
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




@jit
def double_integrator_f_g(x, accel_gain):
    """:class:`~.dynamics.DoubleIntegrator` ``[px, py, vx, vy]``: ``f = [v, 0]``, ``g = [0; gain·I]``."""
    A = x.shape[0]
    f, g = np.zeros((A, 4)), np.zeros((A, 4, 2))
    for a in range(A):
        f[a, 0], f[a, 1] = x[a, 2], x[a, 3]
        g[a, 2, 0], g[a, 3, 1] = accel_gain, accel_gain
    return f, g


@jit
def bicycle_f_g(x, turn_gain, accel_gain):
    """:class:`~.dynamics.UnicycleBicycle` ``[px, py, cosθ, sinθ, v]``."""
    A = x.shape[0]
    f, g = np.zeros((A, 5)), np.zeros((A, 5, 2))
    for a in range(A):
        c, s, v = x[a, 2], x[a, 3], x[a, 4]
        f[a, 0], f[a, 1] = v * c, v * s
        g[a, 2, 0], g[a, 3, 0], g[a, 4, 1] = -turn_gain * v * s, turn_gain * v * c, accel_gain
    return f, g


@jit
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
