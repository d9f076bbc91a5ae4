"""Barrier families of the Frenet bicycle (the driving suite): vehicles and booths as
super-ellipses, the road corridor along the path, the speed limit, the heading limit."""

from __future__ import annotations

import math

import numpy as np
import torch

from ..compiled import empty_rows, jit
from ..dynamics import FrenetBicycle
from .base import Barrier, RowForm, constant_velocity, linear_forms


def frenet_agent_distance(name: str, base_radius: float, **kw) -> Barrier:
    """Paper eq. ``CBF_Constraint``: ``b = Δ² − r(v)²`` with ``r(v) = r₀ + φ_r·v``.

    Ego ``x = [p, d, ψ, v, κ]``; neighbour ``y = [p_j, d_j, ṗ_j, ḋ_j]`` in the ego's Frenet
    frame, moving at constant ``(ṗ_j, ḋ_j)``. Because ``r`` grows with the ego speed the
    control ``a`` appears in ``ḃ``: relative degree 1.
    """

    def fn(x, y, shape):
        r = base_radius + shape[..., 0] * x[..., 3]
        dp, dd = x[..., 0] - y[..., 0], x[..., 1] - y[..., 1]
        return dp * dp + dd * dd - r * r

    return Barrier(name, fn, 1, True, 1, constant_velocity((0, 1), (2, 3)), n_shape_params=1,
                   shape_default=[kw.pop("radius_growth_default", 0.5)], **kw)


def _frenet_rates(x, dyn):
    """``(ṗ, ḋ)`` of the Frenet bicycle ``[p, d, ψ, v, κ]``."""
    d, psi, v, kappa = x[..., 1], x[..., 2], x[..., 3], x[..., 4]
    return v * torch.cos(psi) / (1.0 - d * kappa), v * torch.sin(psi)


def corner_factors(power: int, across_share: float = 0.5) -> tuple[float, float]:
    """``(f_p, f_d)`` with ``f_p^{−q} + f_d^{−q} = 1``: half axes ``f_p a, f_d c`` put the
    super-ellipse through the corner ``(a, c)`` of the rectangle. ``across_share`` ``s`` is the
    corner's share of the lateral term, ``f_d = s^{−1/q}``, ``f_p = (1 − s)^{−1/q}``: ``0.5`` is
    the symmetric fit (both ``2^{1/q}``); nearer 1 the set hugs the rectangle's sides across
    the lane (an object passed alongside) at the price of reaching further along it."""
    if not 0.0 < across_share < 1.0:
        raise ValueError(f"across_share must lie in (0, 1), got {across_share}")
    return (1.0 - across_share) ** (-1.0 / power), across_share ** (-1.0 / power)


def superellipse_axes(along, across, longitudinal_margin: float, lateral_margin: float, power: int,
                      across_share: float = 0.5):
    """Half axes ``(A, C)`` of :func:`frenet_ellipse_distance`'s safe set for summed half extents
    ``along, across`` [m] (tensors or arrays): ``A = f_p along + m_p``, ``C = f_d across + m_d``
    (:func:`corner_factors`), so that the curve passes outside the rectangle's corners."""
    f_p, f_d = corner_factors(power, across_share)
    return f_p * along + longitudinal_margin, f_d * across + lateral_margin


def frenet_ellipse_distance(name: str, longitudinal_margin: float = 1.0, lateral_margin: float = 0.3,
                            power: int = 4, across_share: float = 0.5, **kw) -> Barrier:
    """Paper eq. ``road_boundary``'s inter-agent constraint with a super-elliptic safe set:
    ``b = (Δp/A)^q + (Δd/C)^q − 1`` (``q = power``, even). Unlike the paper's circle it lets two
    cars drive side by side in adjacent lanes, and with ``q = 4`` it hugs the rectangle where
    two bodies overlap much more tightly than an ellipse (``q = 2``).

    Ego ``x = [p, d, ψ, v, κ]`` (Frenet bicycle); other ``y = [p_j, d_j, ṗ_j, ḋ_j, a_j, c_j]``
    in the ego's Frenet frame, moving at constant ``(ṗ_j, ḋ_j)`` (``0`` for obstacles), where
    ``a_j, c_j`` are both bodies' summed half extents along / across the lane (plus, in
    ``a_j``, the speed-dependent part of the radius — the paper's ``r(v)``, e.g. a time
    headway ``τ v`` — held constant over the step). The half axes ``A = f_p a_j + m_p``,
    ``C = f_d c_j + m_d`` make the curve pass outside the rectangle's corners, so ``b ≥ 0``
    implies the bodies are apart (:func:`corner_factors`: ``across_share = 0.5`` is the
    symmetric fit ``f = 2^{1/q}``; towards 1, for objects passed alongside such as the
    tollgate's booths, ``C`` comes down to ``c_j + m_d`` and ``A`` grows).

    A HOCBF of relative degree 2 (paper eq. ``HOCBF``): ``b̈`` holds both controls through
    ``p̈`` and ``d̈``, so braking *and* steering can keep the set (a car drifting sideways into
    its neighbour cannot be stopped by braking alone). Closed form for the Frenet bicycle with
    linear class-K (tested against autodiff), with ``b_p = ∂b/∂Δp`` etc.:

        ``ḃ = b_p Δṗ + b_d Δḋ``,  ``b̈ = b_pp Δṗ² + b_dd Δḋ² + b_p p̈ + b_d d̈``,
        ``p̈ = (a cosψ − v sinψ ψ̇)/(1 − dκ) + v cosψ κ ḋ/(1 − dκ)²``, ``d̈ = a sinψ + v cosψ ψ̇``,
        ``ψ̇ = v ω / L − κ ṗ``.
    """
    if power < 2 or power % 2:
        raise ValueError(f"barrier {name!r}: power must be an even integer >= 2, got {power}")
    q = power
    f_p, f_d = corner_factors(power, across_share)

    def axes(y):
        return superellipse_axes(y[..., 4], y[..., 5], longitudinal_margin, lateral_margin, power, across_share)

    def fn(x, y, shape):
        a, c = axes(y)
        return ((x[..., 0] - y[..., 0]) / a) ** q + ((x[..., 1] - y[..., 1]) / c) ** q - 1.0

    class_k = kw.get("class_k", "linear")

    def rows(x, y, shape, dyn, gains):
        a, c = axes(y)
        X, Y = (x[..., 0] - y[..., 0]) / a, (x[..., 1] - y[..., 1]) / c
        b = X**q + Y**q - 1.0
        b_p, b_d = q * X ** (q - 1) / a, q * Y ** (q - 1) / c
        b_pp, b_dd = q * (q - 1) * X ** (q - 2) / (a * a), q * (q - 1) * Y ** (q - 2) / (c * c)
        d, psi, v, kappa = x[..., 1], x[..., 2], x[..., 3], x[..., 4]
        cos, sin = torch.cos(psi), torch.sin(psi)
        s = 1.0 - d * kappa
        p_dot, d_dot = _frenet_rates(x, dyn)
        dpd, ddd = p_dot - y[..., 2], d_dot - y[..., 3]
        bdot = b_p * dpd + b_d * ddd
        # p̈, d̈ = drift + coefficients of (ω, a)
        p_dd0 = v * sin * kappa * p_dot / s + v * cos * kappa * d_dot / (s * s)
        d_dd0 = -v * cos * kappa * p_dot
        vv_l = v * v / dyn.wheelbase
        lf = b_pp * dpd * dpd + b_dd * ddd * ddd + b_p * p_dd0 + b_d * d_dd0
        lg = torch.stack([b_p * (-vv_l * sin / s) + b_d * vv_l * cos, b_p * cos / s + b_d * sin], -1)
        k1, k2 = gains[..., 0], gains[..., 1]
        return -lg, lf + k1 * bdot + k2 * (bdot + k1 * b), b

    def kernel(dyn):
        wheelbase = float(dyn.wheelbase)
        return lambda x, y, shape, gains, mask: frenet_ellipse_kernel(x, y, gains, mask, longitudinal_margin,
                                                                    lateral_margin, q, f_p, f_d, wheelbase)

    kw.setdefault("learned_orders", (1,))
    key = ("frenet_ellipse", longitudinal_margin, lateral_margin, power, across_share, class_k, kw.get("share", 1.0),
           tuple(kw["learned_orders"]))
    return Barrier(name, fn, 2, True, 1, constant_velocity((0, 1), (2, 3)),
                   forms=linear_forms(class_k, {FrenetBicycle: RowForm(rows, kernel)}), fuse_key=key, **kw)


def frenet_path_corridor(name: str, recovery: float = 0.1, **kw) -> Barrier:
    """Keep the Frenet bicycle's lateral offset ``d`` inside ``[lo, hi]`` read per agent from the
    family's context ``y = [lo, hi]`` (the drivable road edges): ``b = [hi − d, d − lo]``, a
    second-order barrier **along the path** (in the lane's arc length ``p``, gains ``k₁, k₂``
    per metre): ``b'' + (k₁ + k₂) b' + k₁ k₂ b ≥ 0`` with ``' = d/dp``.

    Along the path ``d' = m tan ψ`` (``m = 1 − dκ``) and ``d'' = m² ω / (L cos³ψ) − κ m (tan²ψ +
    sec²ψ)``: the steering alone decides ``d''``, at any speed, so each row bounds ``ω`` only.
    The time-domain HOCBF (:func:`corridor`) has ``d̈ = a sin ψ + …`` instead, which at rest
    reads ``a sin ψ ≤ 0`` at the edge: a vehicle standing at its corridor's edge, heading
    slightly outwards, could never drive off (no acceleration allowed, and the steering acts only
    once it moves). Along the path it drives off steering inwards. Valid while the vehicle moves
    forwards along its lane (``ṗ > 0``; at rest the path it will take is still bounded).

    Outside the corridor (``b < 0``: spawned off-centre, or the Bullet vehicle's drift) the
    return is asked for at a bounded rate: the last term is ``k₁ k₂ max(b, −recovery)`` (a
    saturated class-K function), so the curvature it asks for stays within the steering.
    """
    if recovery <= 0:
        raise ValueError(f"barrier {name!r}: recovery must be > 0, got {recovery}")

    def fn(x, y, shape):
        return torch.stack([y[..., 1] - x[..., 1], x[..., 1] - y[..., 0]], dim=-1)

    def rows(x, y, shape, dyn, gains):
        b = fn(x, y, shape)
        d, psi, kappa = x[..., 1], x[..., 2], x[..., 4]
        m, cos, tan = 1.0 - d * kappa, torch.cos(psi), torch.tan(psi)
        d1 = (m * tan).unsqueeze(-1)  # d'
        free = (-kappa * m * (tan * tan + 1.0 / (cos * cos))).unsqueeze(-1)  # d'' without ω
        gain = (m * m / (dyn.wheelbase * cos ** 3)).unsqueeze(-1)  # ∂d''/∂ω
        sign = x.new_tensor([1.0, -1.0])  # upper: d'' ≤ …; lower: −d'' ≤ …
        k1, k2 = gains[..., 0], gains[..., 1]
        G = torch.zeros(*b.shape, 2, dtype=x.dtype, device=x.device)
        G[..., 0] = sign * gain
        return G, -sign * free - sign * (k1 + k2) * d1 + k1 * k2 * b.clamp(min=-recovery), b

    def kernel(dyn):
        wheelbase = float(dyn.wheelbase)
        return lambda x, y, shape, gains, mask: frenet_path_corridor_kernel(x, y, gains, mask, recovery,
                                                                                   wheelbase)

    kw.setdefault("learned_orders", (1,))
    return Barrier(name, fn, 2, False, 2, None, forms={FrenetBicycle: RowForm(rows, kernel)},
                   requires_form=True, **kw)


def speed_limit(name: str, index: int = 3, position_index: int = 0, **kw) -> Barrier:
    """Keep a speed coordinate under a per-agent limit that may fall along the path:
    ``b = v_lim + s (x_p − p_0) − x_k``, from the family's context ``y = [v_lim, s, p_0]``: the
    limit at the current position ``p_0`` [m/s] and its slope ``s = dv_lim/dp`` there [1/s]
    (``y = [v_lim]``: a constant limit; ``+inf``: none), held over the step. At the current
    state ``b = v_lim − v``; the slope makes ``ḃ = s ṗ − v̇``, so a vehicle at the limit brakes
    as fast as the limit falls ahead of it (the braking envelope before a stop line asks for
    exactly its deceleration) instead of lagging behind it.

    Relative degree 1 wherever ``ẋ_k`` is one control times a constant (the Frenet bicycle's
    ``v̇ = a``): the row is ``a ≤ α b + s ṗ``, one control only, so it is folded into that
    control's bounds (``as_bounds``). The driving suite uses it for the speed that the route's
    curves, an ending lane and a stop line allow within braking distance
    (:mod:`hmarl_cbf.envs.metadrive.route`, :mod:`hmarl_cbf.envs.metadrive.conflicts`).
    """

    def fn(x, y, shape):
        b = y[..., 0] - x[..., index]
        if y.shape[-1] >= 3:
            b = b + y[..., 1] * (x[..., position_index] - y[..., 2])
        return b.unsqueeze(-1)

    class_k = kw.get("class_k", "linear")
    frenet_rows = index == 3 and position_index == 0 and class_k == "linear"

    def rows(x, y, shape, dyn, gains):
        b = fn(x, y, shape)  # ḃ = s ṗ − a: the row −ḃ ≤ α b reads a ≤ α b + s ṗ
        G = torch.zeros(*b.shape, 2, dtype=x.dtype, device=x.device)
        G[..., 1] = 1.0
        h = gains[..., 0] * b
        if y.shape[-1] >= 3:
            h = h + (y[..., 1] * _frenet_rates(x, dyn)[0]).unsqueeze(-1)
        return G, h, b

    def kernel(dyn):

        def numpy_rows(x, y, shape, gains, mask):
            A = x.shape[0]
            b = (y[:, 0] - x[:, index])[:, None]
            G = np.zeros((A, 1, 2))
            G[:, 0, 1] = 1.0
            if y.shape[1] >= 3:  # with the slope s: b += s (p − p₀), and ḃ gains s ṗ
                b = b + (y[:, 1] * (x[:, 0] - y[:, 2]))[:, None]
                h = gains[:, :, 0] * b + (y[:, 1] * x[:, 3] * np.cos(x[:, 2]) / (1.0 - x[:, 1] * x[:, 4]))[:, None]
            else:
                h = gains[:, :, 0] * b
            G[~mask] = 0.0
            h, b = np.where(mask, h, np.inf), np.where(mask, b, np.inf)
            return G, h, b
        return numpy_rows

    kw.setdefault("learned_orders", ())
    kw.setdefault("as_bounds", True)
    forms = {FrenetBicycle: RowForm(rows, kernel)} if frenet_rows else {}
    return Barrier(name, fn, 1, False, 1, None, forms=forms, **kw)


def frenet_heading_limit(name: str, limit: float, recovery: float = 0.05, steer_share: float = 0.8,
                         **kw) -> Barrier:
    """Keep the Frenet bicycle's body heading relative to its lane within ``±limit`` [rad]:
    ``b = [limit − θ, θ + limit]`` with ``θ = ψ − o``, where ``o`` is the family's context
    ``y = [o]`` (optional, held over the step): how far the planning heading ``ψ`` (the course,
    where the driving suite uses it) is turned from the body's. Relative degree 1 through the
    steering (``ψ̇ = v ω / L − κ ṗ``), so each row involves ``ω`` only and is folded into its
    bounds.

    With it, the body's extent across the lane, ``½ (W cos θ + L |sin θ|)``, never exceeds its
    value at ``limit`` (it grows with ``|θ|`` while ``tan |θ| < L / W``), so a road corridor on
    ``d`` that keeps that much room to each edge keeps the whole body on the road — without a
    bound that moves with the state (see :meth:`MetaDriveEnv.make_safety_layer
    <hmarl_cbf.envs.metadrive.env.MetaDriveEnv.make_safety_layer>`).

    **Per metre travelled.** The condition is ``ḃ ≥ −α |v| max(b, −recovery)`` (``α`` [1/m]):
    the heading only changes as the vehicle moves, so the class-K rate scales with the speed,
    and each row is a bound on the path's curvature, the same at any speed. At rest it reads
    ``0 ≥ 0``: a vehicle that stopped beyond the limit may start again, and steers back as it
    moves, at no more than ``α · recovery`` rad per metre (a saturated class-K function, so
    that the return asks for a curvature the steering has). Forward invariance of ``b ≥ 0``
    holds for any bounded gain ``α |v| ≥ 0`` (comparison lemma: ``b(t) ≥ b(0) exp(−∫ α |v|
    dt)``). Needs the Frenet bicycle.

    **A return the steering has.** With a second context column ``y = [o, w]`` (the vehicle's
    steering bound ``|ω| ≤ w``), a row beyond its limit (``b < 0``) asks for no more than
    ``steer_share · w`` of steering: near the inside of a curve tighter than the vehicle can
    turn, the lane's own rotation ``κ ṗ`` can exceed any return, and a row that asks for the
    impossible sends the QP to its fallback, which brakes and leaves the vehicle standing for
    good. Capped, the vehicle steers hard and moves out to where the lane turns less. Rows at or
    inside their limit are never capped.
    """
    if limit <= 0 or recovery <= 0 or not 0 < steer_share <= 1:
        raise ValueError(f"barrier {name!r}: limit and recovery must be > 0 and steer_share in (0, 1], "
                         f"got {limit}, {recovery}, {steer_share}")

    def fn(x, y, shape):
        theta = x[..., 2] if y is None else x[..., 2] - y[..., 0]
        return torch.stack([limit - theta, theta + limit], -1)

    def rows(x, y, shape, dyn, gains):
        b = fn(x, y, shape)
        v, kappa = x[..., 3], x[..., 4]
        p_dot, _ = _frenet_rates(x, dyn)
        sign = x.new_tensor([1.0, -1.0])  # upper: ψ̇ ≤ α |v| b; lower: −ψ̇ ≤ α |v| b
        G = torch.zeros(*b.shape, 2, dtype=x.dtype, device=x.device)
        G[..., 0] = sign * (v / dyn.wheelbase).unsqueeze(-1)
        rate = gains[..., 0] * v.abs().unsqueeze(-1) * b.clamp(min=-recovery)
        h = rate + sign * (kappa * p_dot).unsqueeze(-1)
        if y is not None and y.shape[-1] > 1:  # beyond the limit, ask for at most steer_share of the steering
            floor = (-steer_share * v.abs() / dyn.wheelbase * y[..., 1]).unsqueeze(-1)
            h = torch.where(b < 0, torch.maximum(h, floor), h)
        return G, h, b

    def kernel(dyn):
        wheelbase = float(dyn.wheelbase)

        def numpy_rows(x, y, shape, gains, mask):
            offset = np.zeros(x.shape[0]) if y is None else np.ascontiguousarray(y[:, 0])
            steer = np.full(x.shape[0], np.inf) if y is None or y.shape[1] < 2 else np.ascontiguousarray(y[:, 1])
            return frenet_heading_kernel(x, offset, steer, gains, mask, limit, recovery, steer_share, wheelbase)
        return numpy_rows

    kw.setdefault("learned_orders", ())
    kw.setdefault("as_bounds", True)
    return Barrier(name, fn, 1, False, 2, None, forms={FrenetBicycle: RowForm(rows, kernel)},
                   requires_form=True, **kw)


# ---------------------------------------------------------------- compiled kernels (numpy rows for rollouts)
@jit
def frenet_ellipse_kernel(x, y, gains, mask, long_margin, lat_margin, q, f_p, f_d, wheelbase):
    """HOCBF rows of :func:`~.barriers.frenet_ellipse_distance` for the Frenet bicycle
    (linear class-K): ``b = (Δp/A)^q + (Δd/C)^q − 1`` with ``A = f_p a + m_p``, ``C = f_d c +
    m_d`` (:func:`~.barriers.corner_factors`), see its docstring for the terms."""
    A, K = mask.shape
    G, h, b = empty_rows(A, K)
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


@jit
def frenet_path_corridor_kernel(x, bounds, gains, mask, recovery, wheelbase):
    """Rows of :func:`~.barriers.frenet_path_corridor`: ``b = [hi − d, d − lo]`` with ``bounds
    [A, 2] = (lo, hi)``, second order along the path (``d'' = m² ω / (L cos³ψ) − κ m (tan²ψ + sec²ψ)``),
    the last term saturated at ``b = −recovery``."""
    A, K = mask.shape
    G, h, b = empty_rows(A, K)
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


@jit
def frenet_heading_kernel(x, offset, steer, gains, mask, limit, recovery, steer_share, wheelbase):
    """Rows of :func:`~.barriers.frenet_heading_limit` (relative degree 1, linear class-K per
    metre, saturated): ``θ = ψ − offset``, ``b = [limit − θ, θ + limit]``,
    ``±(v/L) ω ≤ α |v| max(b, −recovery) ± κ ṗ``; a row with ``b < 0`` asks for at most
    ``steer_share · steer`` of steering (``steer = inf``: uncapped)."""
    A, K = mask.shape
    G, h, b = empty_rows(A, K)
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
