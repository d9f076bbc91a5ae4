"""Barrier families of planar positions (the LiDAR suite): distances to agents and discs,
half-planes; closed forms for the double integrator and DGPPO's bicycle."""

from __future__ import annotations

import numpy as np
import torch

from ..compiled import empty_rows, jit
from ..dynamics import DoubleIntegrator, UnicycleBicycle
from ..lie import DriftFn
from .base import Barrier, RowForm, constant_velocity, hocbf_rhs, linear_forms, per_slot


def double_integrator_distance_rows(x, y, radius, other_velocity, dyn, gains):
    """Closed-form HOCBF rows of ``b = ‖p − q‖² − R²`` for the double integrator (linear
    class-K): ``ψ₁ = ḃ + k₁b``, ``L_f ψ₁ = 2‖Δv‖² + k₁ḃ``, ``L_g ψ₁ = 2 g_a Δp``.

    With ``dyn.dt > 0`` the rows are those of the Euler-discretised system, exactly: then
    ``b' − b = dt ḃ + dt²‖Δv‖²`` (so ``ψ ≥ 0`` gives ``b' ≥ (1 − k₁dt) b``) and
    ``ψ' − ψ = dt [2‖Δv‖²(1 + k₁dt/2) + k₁ḃ] + 2 g dt (Δp + dt Δv)·Δu``, which is linear in
    the controls; the row ``ψ' ≥ (1 − k₂dt) ψ`` replaces ``Δp`` by ``Δp + dt Δv`` in ``L_g ψ``
    and adds ``k₁ dt ‖Δv‖²``. Continuous-time rows let the ``dt²`` terms erode ``ψ``
    (collisions with large learned gains); these do not."""
    dp = x[..., :2] - y[..., :2]
    dv = x[..., 2:4] - other_velocity
    b = (dp * dp).sum(-1) - radius * radius
    bdot = 2.0 * (dp * dv).sum(-1)
    dv2 = (dv * dv).sum(-1)
    h = hocbf_rhs(2.0 * dv2 + gains[..., 0] * dyn.dt * dv2, bdot, b, gains)
    return -2.0 * dyn.accel_gain * (dp + dyn.dt * dv), h, b


def bicycle_coasting_drift(y: torch.Tensor) -> torch.Tensor:
    """A neighbour bicycle ``[px, py, cosθ, sinθ, v]`` coasting: ``ṗ = v [cosθ, sinθ]``."""
    d = torch.zeros_like(y)
    d[..., 0] = y[..., 4] * y[..., 2]
    d[..., 1] = y[..., 4] * y[..., 3]
    return d


def bicycle_rows(w, curvature, bdot, b, x, dyn, gains):
    """Closed-form HOCBF rows for DGPPO's bicycle and a barrier of the ego position with
    ``∇_p b = w`` (linear class-K): ``ψ = ḃ + k₁b``; since ``d/dt (v h) = g_a u₁ h + g_θ v² u₀ h⊥``
    (``h = [cosθ, sinθ]``), ``L_g ψ = [g_θ v² w·h⊥, g_a w·h]`` and ``L_f ψ = ẇ·Δv + k₁ḃ`` with
    ``curvature = ẇ·Δv`` (``2‖Δv‖²`` for a squared distance, 0 for a half-plane)."""
    c, s_, v = x[..., 2], x[..., 3], x[..., 4]
    h = torch.stack([c, s_], -1)
    h_perp = torch.stack([-s_, c], -1)
    if w.dim() == h.dim() + 1:  # several rows per state (both walls of a corridor)
        h, h_perp, v = h.unsqueeze(-2), h_perp.unsqueeze(-2), v.unsqueeze(-1)
    lg0 = dyn.turn_gain * v * v * (w * h_perp).sum(-1)
    lg1 = dyn.accel_gain * (w * h).sum(-1)
    return -torch.stack([lg0, lg1], -1), hocbf_rhs(curvature, bdot, b, gains), b


def agent_distance(name: str, min_distance: float, position: tuple[int, int] = (0, 1),
                   velocity: tuple[int, int] | None = (2, 3), relative_degree: int = 2, margin_scale: float = 0.1,
                   drift: DriftFn | None = None, **kw) -> Barrier:
    """``b = ‖p_i − p_j‖² − (D (1 + margin_scale·φ))²`` to every neighbour ``j``.

    ``y`` is the neighbour's state in the ego's layout (positions at ``position``). Without an
    explicit ``drift`` the neighbour moves at its own constant velocity (entries ``velocity``).
    ``D = min_distance`` is the physical minimum (e.g. ``2r``); the learned ``φ`` only inflates it.
    """
    i, j = position

    def radius(shape):
        return min_distance * (1.0 + margin_scale * shape[..., 0])

    def fn(x, y, shape):
        dx, dy = x[..., i] - y[..., i], x[..., j] - y[..., j]
        return dx * dx + dy * dy - radius(shape) ** 2

    forms = {}
    if drift is None and velocity is not None:
        drift = constant_velocity(position, velocity)
        if tuple(position) == (0, 1) and tuple(velocity) == (2, 3) and relative_degree == 2:
            def kernel(dyn):
                gain, dt = float(dyn.accel_gain), float(dyn.dt)
                return lambda x, y, shape, gains, mask: double_integrator_distance_kernel(
                    x, y, per_slot(radius(shape), mask), True, gains, mask, gain, dt)

            forms[DoubleIntegrator] = RowForm(
                lambda x, y, shape, dyn, gains: double_integrator_distance_rows(x, y, radius(shape), y[..., 2:4], dyn,
                                                                                gains), kernel)
    return Barrier(name, fn, relative_degree, True, 1, drift, n_shape_params=1,
                   shape_default=[kw.pop("margin_default", 0.5)],
                   forms=linear_forms(kw.get("class_k", "linear"), forms), **kw)


def bicycle_agent_distance(name: str, min_distance: float, margin_scale: float = 0.1, **kw) -> Barrier:
    """:func:`agent_distance` between DGPPO bicycles ``[px, py, cosθ, sinθ, v]`` (neighbours coast
    along their heading), relative degree 2, with closed-form rows for
    :class:`~hmarl_cbf.safety.dynamics.UnicycleBicycle` (autodiff otherwise)."""
    base = agent_distance(name, min_distance, velocity=None, drift=bicycle_coasting_drift,
                          margin_scale=margin_scale, **kw)

    def rows(x, y, shape, dyn, gains):
        radius = min_distance * (1.0 + margin_scale * shape[..., 0])
        dp = x[..., :2] - y[..., :2]
        dv = x[..., 4:5] * x[..., 2:4] - y[..., 4:5] * y[..., 2:4]
        b = (dp * dp).sum(-1) - radius * radius
        bdot = 2.0 * (dp * dv).sum(-1)
        return bicycle_rows(2.0 * dp, 2.0 * (dv * dv).sum(-1), bdot, b, x, dyn, gains)

    def kernel(dyn):
        tg, ag = float(dyn.turn_gain), float(dyn.accel_gain)
        return lambda x, y, shape, gains, mask: bicycle_distance_kernel(
            x, y, per_slot(min_distance * (1.0 + margin_scale * shape[:, 0]), mask), gains, mask, tg, ag)

    base.forms = linear_forms(base.class_k, {UnicycleBicycle: RowForm(rows, kernel)})
    return base


def circle_obstacle(name: str, agent_radius: float, position=(0, 1), relative_degree=2,
                    margin_scale: float = 0.1, **kw) -> Barrier:
    """``b = ‖p − c‖² − (ρ + r (1 + margin_scale·φ))²`` to static discs ``y = [cx, cy, ρ]``."""
    i, j = position

    def radius(y, shape):
        return y[..., 2] + agent_radius * (1.0 + margin_scale * shape[..., 0])

    def fn(x, y, shape):
        dx, dy = x[..., i] - y[..., 0], x[..., j] - y[..., 1]
        return dx * dx + dy * dy - radius(y, shape) ** 2

    forms = {}
    if tuple(position) == (0, 1) and relative_degree == 2:
        def kernel(dyn):
            gain, dt = float(dyn.accel_gain), float(dyn.dt)
            return lambda x, y, shape, gains, mask: double_integrator_distance_kernel(
                x, y, np.ascontiguousarray(y[..., 2] + agent_radius * (1.0 + margin_scale * shape[:, :1])), False,
                gains, mask, gain, dt)

        forms[DoubleIntegrator] = RowForm(
            lambda x, y, shape, dyn, gains: double_integrator_distance_rows(x, y, radius(y, shape),
                                                                            torch.zeros_like(x[..., 2:4]), dyn, gains),
            kernel)
    return Barrier(name, fn, relative_degree, True, 1, None, n_shape_params=1,
                   shape_default=[kw.pop("margin_default", 0.5)],
                   forms=linear_forms(kw.get("class_k", "linear"), forms), **kw)


def halfspace(name: str, agent_radius: float, position=(0, 1), relative_degree=2,
              margin_scale: float = 0.1, **kw) -> Barrier:
    """``b = n·p − o − r (1 + margin_scale·φ)`` for static half-planes ``y = [nx, ny, o]``.

    With ``n`` the outward unit normal at the point of a convex obstacle closest to the agent,
    ``b ≥ 0`` implies the exact distance to the obstacle is at least the agent radius.
    """
    i, j = position

    def margin(shape):
        return agent_radius * (1.0 + margin_scale * shape[..., 0])

    def fn(x, y, shape):
        return y[..., 0] * x[..., i] + y[..., 1] * x[..., j] - y[..., 2] - margin(shape)

    def integrator_rows(x, y, shape, dyn, gains):
        n, b = y[..., :2], fn(x, y, shape)
        return -dyn.accel_gain * n, hocbf_rhs(0.0, (n * x[..., 2:4]).sum(-1), b, gains), b

    def bicycle(x, y, shape, dyn, gains):
        n, b = y[..., :2], fn(x, y, shape)
        return bicycle_rows(n, torch.zeros_like(b), x[..., 4] * (n * x[..., 2:4]).sum(-1), b, x, dyn, gains)

    def integrator_kernel(dyn):
        ag = float(dyn.accel_gain)
        return lambda x, y, shape, gains, mask: double_integrator_halfspace_kernel(
            x, y, np.ascontiguousarray(margin(shape)), gains, mask, ag)

    def bicycle_kernel(dyn):
        tg, ag = float(dyn.turn_gain), float(dyn.accel_gain)
        return lambda x, y, shape, gains, mask: bicycle_halfspace_kernel(
            x, y, np.ascontiguousarray(margin(shape)), gains, mask, tg, ag)

    forms = {}
    if tuple(position) == (0, 1) and relative_degree == 2:
        forms = {DoubleIntegrator: RowForm(integrator_rows, integrator_kernel),
                 UnicycleBicycle: RowForm(bicycle, bicycle_kernel)}
    return Barrier(name, fn, relative_degree, True, 1, None, n_shape_params=1,
                   shape_default=[kw.pop("margin_default", 0.5)],
                   forms=linear_forms(kw.get("class_k", "linear"), forms), **kw)


# ---------------------------------------------------------------- compiled kernels (numpy rows for rollouts)
@jit
def bicycle_position_row(wx, wy, curvature, bdot, bk, c, s, v, k1, k2, turn_gain, accel_gain):
    """``(G₀, G₁, h)`` of a barrier of the bicycle's position with ``∇_p b = w``
    (:func:`.barriers.planar.bicycle_rows`)."""
    lg0 = turn_gain * v * v * (-wx * s + wy * c)
    lg1 = accel_gain * (wx * c + wy * s)
    return -lg0, -lg1, curvature + k1 * bdot + k2 * (bdot + k1 * bk)


@jit
def double_integrator_distance_kernel(x, y, radius, moving, gains, mask, accel_gain, dt):
    """HOCBF rows of ``b = ‖p − q‖² − R²`` (``radius [A, K]``) for the double integrator, exact
    for the Euler-discretised system when ``dt > 0`` (:func:`.barriers.planar.double_integrator_distance_kernel`);
    the other object moves at ``y[..., 2:4]`` when ``moving``, else it is static."""
    A, K = mask.shape
    G, h, b = empty_rows(A, K)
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


@jit
def double_integrator_halfspace_kernel(x, y, margin, gains, mask, accel_gain):
    """HOCBF rows of ``b = n·p − o − margin`` (``y = [nx, ny, o]``, ``margin [A]``)."""
    A, K = mask.shape
    G, h, b = empty_rows(A, K)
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


@jit
def bicycle_distance_kernel(x, y, radius, gains, mask, turn_gain, accel_gain):
    """HOCBF rows of ``b = ‖p − q‖² − R²`` between bicycles (neighbours ``y = [px, py, cosθ,
    sinθ, v]`` coast along their heading)."""
    A, K = mask.shape
    G, h, b = empty_rows(A, K)
    for a in range(A):
        c, s, v = x[a, 2], x[a, 3], x[a, 4]
        for k in range(K):
            if not mask[a, k]:
                continue
            dpx, dpy = x[a, 0] - y[a, k, 0], x[a, 1] - y[a, k, 1]
            dvx, dvy = v * c - y[a, k, 4] * y[a, k, 2], v * s - y[a, k, 4] * y[a, k, 3]
            bk = dpx * dpx + dpy * dpy - radius[a, k] * radius[a, k]
            bdot = 2.0 * (dpx * dvx + dpy * dvy)
            G[a, k, 0], G[a, k, 1], h[a, k] = bicycle_position_row(
                2.0 * dpx, 2.0 * dpy, 2.0 * (dvx * dvx + dvy * dvy), bdot, bk, c, s, v, gains[a, k, 0], gains[a, k, 1],
                turn_gain, accel_gain)
            b[a, k] = bk
    return G, h, b


@jit
def bicycle_halfspace_kernel(x, y, margin, gains, mask, turn_gain, accel_gain):
    """HOCBF rows of ``b = n·p − o − margin`` for the bicycle (``y = [nx, ny, o]``)."""
    A, K = mask.shape
    G, h, b = empty_rows(A, K)
    for a in range(A):
        c, s, v = x[a, 2], x[a, 3], x[a, 4]
        for k in range(K):
            if not mask[a, k]:
                continue
            nx, ny = y[a, k, 0], y[a, k, 1]
            bk = nx * x[a, 0] + ny * x[a, 1] - y[a, k, 2] - margin[a]
            G[a, k, 0], G[a, k, 1], h[a, k] = bicycle_position_row(nx, ny, 0.0, v * (nx * c + ny * s), bk, c, s, v,
                                                                   gains[a, k, 0], gains[a, k, 1], turn_gain,
                                                                   accel_gain)
            b[a, k] = bk
    return G, h, b
