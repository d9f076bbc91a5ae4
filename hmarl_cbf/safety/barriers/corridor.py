"""The corridor family: one state coordinate kept inside ``[lower, upper]``, for every dynamics model."""

from __future__ import annotations

import math

import numpy as np
import torch

from ..compiled import empty_rows, jit
from ..dynamics import DoubleIntegrator, FrenetBicycle, UnicycleBicycle
from .base import Barrier, RowForm, hocbf_rhs, linear_forms
from .frenet import _frenet_rates
from .planar import bicycle_position_row, bicycle_rows


def corridor(name: str, index: int = 1, lower: float | None = None, upper: float | None = None,
             relative_degree: int = 2, **kw) -> Barrier:
    """Keep one state coordinate inside ``[lower, upper]``: ``b = [upper − x_k, x_k − lower]``.

    Bounds given as numbers are fixed; a bound given as ``None`` is read per agent from the
    family's context ``y = [lower, upper]`` (e.g. the distances to the drivable road edges).
    For the Frenet bicycle with ``index = 1`` this is the road boundary ``|d| ≤ c`` of paper
    eq. ``road_boundary``; for the double integrator it keeps an agent inside the arena.
    Closed forms (linear class-K, relative degree 2) for a position coordinate under the double
    integrator (``b̈ = ∓ g u_k``) or DGPPO's bicycle, and for ``d`` under the Frenet bicycle.
    """

    def fn(x, y, shape):
        lo = y[..., 0] if lower is None else lower
        hi = y[..., 1] if upper is None else upper
        return torch.stack([hi - x[..., index], x[..., index] - lo], dim=-1)

    def frenet(x, y, shape, dyn, gains):
        """``b̈`` of ``hi − d`` is ``−(a sinψ + v cosψ ψ̇)``, ``ψ̇ = v ω / L − κ ṗ``."""
        b = fn(x, y, shape)  # [..., 2]
        psi, v, kappa = x[..., 2], x[..., 3], x[..., 4]
        p_dot, d_dot = _frenet_rates(x, dyn)
        sign = x.new_tensor([-1.0, 1.0])  # upper, lower
        bdot = sign * d_dot.unsqueeze(-1)
        lf = sign * (-(v * torch.cos(psi) * kappa * p_dot)).unsqueeze(-1)
        lg = sign.unsqueeze(-1) * torch.stack([v * v * torch.cos(psi) / dyn.wheelbase, torch.sin(psi)], -1
                                              ).unsqueeze(-2)
        return -lg, hocbf_rhs(lf, bdot, b, gains), b

    def bicycle(x, y, shape, dyn, gains):
        b = fn(x, y, shape)
        w = x.new_zeros(*b.shape, 2)
        w[..., 0, index], w[..., 1, index] = -1.0, 1.0
        vk = x[..., 4] * x[..., 2 + index]
        return bicycle_rows(w, torch.zeros_like(b), torch.stack([-vk, vk], -1), b, x, dyn, gains)

    def integrator(x, y, shape, dyn, gains):
        b = fn(x, y, shape)
        v = x[..., 2 + index]
        G = x.new_zeros(*b.shape, 2)
        G[..., 0, index] = dyn.accel_gain
        G[..., 1, index] = -dyn.accel_gain
        return G, hocbf_rhs(0.0, torch.stack([-v, v], -1), b, gains), b

    def numpy_rows(kernel):
        """The kernel's rows with the bounds read as ``[A, 2] = (lo, hi)``."""
        def rows(x, y, shape, gains, mask):
            bounds = np.empty((x.shape[0], 2))
            bounds[:, 0] = y[:, 0] if lower is None else lower
            bounds[:, 1] = y[:, 1] if upper is None else upper
            return kernel(x, bounds, gains, mask)
        return rows

    def frenet_kernel(dyn):
        wheelbase = float(dyn.wheelbase)
        return numpy_rows(lambda x, b, g, mask: frenet_corridor_kernel(x, b, g, mask, wheelbase))

    def bicycle_kernel(dyn):
        tg, ag = float(dyn.turn_gain), float(dyn.accel_gain)
        return numpy_rows(lambda x, b, g, mask: bicycle_corridor_kernel(x, b, index, g, mask, tg, ag))

    def integrator_kernel(dyn):
        ag = float(dyn.accel_gain)
        return numpy_rows(lambda x, b, g, mask: double_integrator_corridor_kernel(x, b, index, g, mask, ag))

    forms = {}
    if index in (0, 1) and relative_degree == 2:
        forms = {UnicycleBicycle: RowForm(bicycle, bicycle_kernel),
                 DoubleIntegrator: RowForm(integrator, integrator_kernel)}
        if index == 1:
            forms[FrenetBicycle] = RowForm(frenet, frenet_kernel)
    return Barrier(name, fn, relative_degree, False, 2, None, forms=linear_forms(kw.get("class_k", "linear"), forms),
                   **kw)


# ---------------------------------------------------------------- compiled kernels (numpy rows for rollouts)
@jit
def frenet_corridor_kernel(x, bounds, gains, mask, wheelbase):
    """HOCBF rows of :func:`~.barriers.corridor` on ``d`` (index 1) for the Frenet bicycle:
    ``b = [hi − d, d − lo]`` with ``bounds [A, 2] = (lo, hi)``, ``b̈ = ∓(a sinψ + v cosψ ψ̇)``."""
    A, K = mask.shape
    G, h, b = empty_rows(A, K)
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


@jit
def double_integrator_corridor_kernel(x, bounds, index, gains, mask, accel_gain):
    """HOCBF rows of :func:`~.barriers.corridor` on position ``index``: ``b = [hi − x_k, x_k − lo]``
    (``bounds [A, 2] = (lo, hi)``), ``b̈ = ∓ gain·u_k``."""
    A, K = mask.shape
    G, h, b = empty_rows(A, K)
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


@jit
def bicycle_corridor_kernel(x, bounds, index, gains, mask, turn_gain, accel_gain):
    """HOCBF rows of :func:`~.barriers.corridor` on position ``index`` for the bicycle."""
    A, K = mask.shape
    G, h, b = empty_rows(A, K)
    for a in range(A):
        c, s, v = x[a, 2], x[a, 3], x[a, 4]
        vk = v * x[a, 2 + index]
        for k in range(2):
            if not mask[a, k]:
                continue
            sign = -1.0 if k == 0 else 1.0  # upper, lower
            bk = bounds[a, 1] - x[a, index] if k == 0 else x[a, index] - bounds[a, 0]
            wx, wy = (sign, 0.0) if index == 0 else (0.0, sign)
            G[a, k, 0], G[a, k, 1], h[a, k] = bicycle_position_row(wx, wy, 0.0, sign * vk, bk, c, s, v,
                                                                   gains[a, k, 0], gains[a, k, 1], turn_gain,
                                                                   accel_gain)
            b[a, k] = bk
    return G, h, b
