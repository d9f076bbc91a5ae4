"""Barrier-function families: what must stay ``≥ 0`` for an agent to be safe.

A :class:`Barrier` is one family of constraints of the same form — e.g. "distance to every
neighbour", "distance to every obstacle", "inside both road edges". Families over other
objects (``needs_other=True``) are evaluated for every (agent, object) pair of a padded
``[B, N, K, ny]`` tensor with a mask; state families return their ``n_values`` barriers
directly from the ego state. Each family has learnable shape parameters (e.g. a safety
margin or the speed-dependent radius ``r(v)`` of paper eq. ``road_boundary``) and one
class-K gain per relative-degree order; the safety layer owns their values.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from . import compiled as kernels
from .class_k import ClassKName, get_class_k
from .lie import DriftFn

#: ``fn(x [..., nx], y [..., ny] | None, shape [..., n_shape]) -> b [...]`` (or ``[..., K]``).
ShapedBarrierFn = Callable[[torch.Tensor, torch.Tensor | None, torch.Tensor], torch.Tensor]


@dataclass
class Barrier:
    """One family of barrier constraints.

    Attributes:
        name: unique name (used for parameter names, e.g. ``cbf/agents/alpha``).
        fn: the barrier, see :data:`ShapedBarrierFn`; ``b ≥ 0`` is safe.
        relative_degree: 1 (control appears in ``ḃ``) or 2 (HOCBF, paper eq. ``HOCBF``).
        needs_other: evaluated per (agent, other object) pair; else per agent.
        n_values: barriers per agent of a state family (ignored when ``needs_other``).
        drift: ``ẏ = drift(y)`` of the other object (``None``: static).
        class_k: class-K function name of every order.
        n_shape_params: number of learnable shape parameters.
        alpha_default, shape_default: default parameter values (in ``(0, φ_max]``).
        analytic: optional closed-form rows ``(x, y, shape, dyn, gains) -> (G, h, b)`` or
            ``None`` when it does not apply to ``dyn``; a speed-up only, tested against
            the autodiff rows, which are used whenever it returns ``None``.
        compiled: optional ``dyn -> rows`` giving the same rows as ``analytic`` as a numpy
            function for rollouts (contract in :mod:`.compiled`), or ``None`` when there is
            none for ``dyn``; a speed-up only, tested against ``analytic``.
        share: this agent's share of a reciprocal constraint: the row ``G u ≤ h`` becomes
            ``G u ≤ share·h``. With ``0.5`` for agent–agent barriers that *both* agents
            enforce, the two rows add up to the full CBF condition of the pair (each agent
            takes half of the required correction, instead of assuming the other does not
            react).
        learned_orders: the HOCBF orders whose class-K gain the policy sets through ``φ``
            (default: all); the others stay at ``alpha_default``. A first-order gain that
            changes from step to step can make ``ψ₁ = ḃ + k₁b`` jump below zero and break
            forward invariance, while any second-order gain in ``(0, 1/dt]`` keeps it.
        learn_shape: whether ``φ`` sets the shape parameters (else ``shape_default``); a
            radius that changes between steps, or differs between the two agents of a
            reciprocal pair, breaks the same argument.
        as_bounds: every row of the family involves a single control (e.g. a wall under the
            double integrator), so it is folded into that control's bounds instead of adding
            QP rows; the CBF relaxation of infeasible QPs still relaxes it.
        relaxable: whether the CBF relaxation of an infeasible QP may soften this family's
            rows (``False``: they stay hard there too — a road edge that must not be traded for
            a neighbour's clearance; if the hard rows alone admit no control, the fallback acts).
        fuse_key: families with the same key (and adjacent in the layer's list) compute the
            same rows from the same kind of objects, so the layer evaluates them in one call
            on their concatenated objects, each slot with its own family's gains (fewer tensor
            operations; the rows are identical). ``None``: evaluated alone.
    """

    name: str
    fn: ShapedBarrierFn
    relative_degree: int = 1
    needs_other: bool = True
    n_values: int = 1
    drift: DriftFn | None = None
    class_k: ClassKName = "linear"
    n_shape_params: int = 0
    alpha_default: float = 1.0
    shape_default: list[float] = field(default_factory=list)
    analytic: Callable | None = None
    compiled: Callable | None = None
    share: float = 1.0
    as_bounds: bool = False
    learned_orders: tuple[int, ...] | None = None
    learn_shape: bool = True
    relaxable: bool = True
    fuse_key: tuple | None = None

    def __post_init__(self):
        if self.learned_orders is None:
            self.learned_orders = tuple(range(self.relative_degree))
        self.learned_orders = tuple(self.learned_orders)
        if any(k not in range(self.relative_degree) for k in self.learned_orders):
            raise ValueError(f"barrier {self.name!r}: learned_orders must be in 0..{self.relative_degree - 1}")
        if not 0.0 < self.share <= 1.0:
            raise ValueError(f"barrier {self.name!r}: share must be in (0, 1]")
        if self.relative_degree not in (1, 2):
            raise ValueError(f"barrier {self.name!r}: relative_degree must be 1 or 2")
        if len(self.shape_default) != self.n_shape_params:
            raise ValueError(f"barrier {self.name!r}: need {self.n_shape_params} shape defaults")
        get_class_k(self.class_k)


def _constant_velocity(pos: tuple[int, int], vel: tuple[int, int]) -> DriftFn:
    def drift(y):
        d = torch.zeros_like(y)
        d[..., list(pos)] = y[..., list(vel)]
        return d

    return drift


def _double_integrator_distance_rows(x, y, radius, other_velocity, dyn, gains, class_k, degree):
    """Closed-form HOCBF rows of ``b = ‖p − q‖² − R²`` for the double integrator (linear
    class-K only): ``ψ₁ = ḃ + k₁b``, ``L_f ψ₁ = 2‖Δv‖² + k₁ḃ``, ``L_g ψ₁ = 2 g_a Δp``.

    With ``dyn.dt > 0`` the rows are those of the Euler-discretised system, exactly: then
    ``b' − b = dt ḃ + dt²‖Δv‖²`` (so ``ψ ≥ 0`` gives ``b' ≥ (1 − k₁dt) b``) and
    ``ψ' − ψ = dt [2‖Δv‖²(1 + k₁dt/2) + k₁ḃ] + 2 g dt (Δp + dt Δv)·Δu``, which is linear in
    the controls; the row ``ψ' ≥ (1 − k₂dt) ψ`` replaces ``Δp`` by ``Δp + dt Δv`` in ``L_g ψ``
    and adds ``k₁ dt ‖Δv‖²``. Continuous-time rows let the ``dt²`` terms erode ``ψ``
    (collisions with large learned gains); these do not."""
    from .dynamics import DoubleIntegrator

    if not isinstance(dyn, DoubleIntegrator) or class_k != "linear" or degree != 2:
        return None
    dp = x[..., :2] - y[..., :2]
    dv = x[..., 2:4] - other_velocity
    b = (dp * dp).sum(-1) - radius * radius
    bdot = 2.0 * (dp * dv).sum(-1)
    k1, k2 = gains[..., 0], gains[..., 1]
    psi = bdot + k1 * b
    dv2 = (dv * dv).sum(-1)
    h = 2.0 * dv2 + k1 * bdot + k2 * psi + k1 * dyn.dt * dv2
    return -2.0 * dyn.accel_gain * (dp + dyn.dt * dv), h, b


def bicycle_coasting_drift(y: torch.Tensor) -> torch.Tensor:
    """A neighbour bicycle ``[px, py, cosθ, sinθ, v]`` coasting: ``ṗ = v [cosθ, sinθ]``."""
    d = torch.zeros_like(y)
    d[..., 0] = y[..., 4] * y[..., 2]
    d[..., 1] = y[..., 4] * y[..., 3]
    return d


def _bicycle_rows(w, curvature, bdot, b, x, dyn, gains):
    """Closed-form HOCBF rows for DGPPO's bicycle and a barrier of the ego position with
    ``∇_p b = w`` (linear class-K): ``ψ = ḃ + k₁b``; since ``d/dt (v h) = g_a u₁ h + g_θ v² u₀ h⊥``
    (``h = [cosθ, sinθ]``), ``L_g ψ = [g_θ v² w·h⊥, g_a w·h]`` and ``L_f ψ = ẇ·Δv + k₁ḃ`` with
    ``curvature = ẇ·Δv`` (``2‖Δv‖²`` for a squared distance, 0 for a half-plane)."""
    c, s_, v = x[..., 2], x[..., 3], x[..., 4]
    h = torch.stack([c, s_], -1)
    h_perp = torch.stack([-s_, c], -1)
    if w.dim() == h.dim() + 1:  # several rows per state (both walls of a corridor)
        h, h_perp, v = h.unsqueeze(-2), h_perp.unsqueeze(-2), v.unsqueeze(-1)
    k1, k2 = gains[..., 0], gains[..., 1]
    psi = bdot + k1 * b
    lg0 = dyn.turn_gain * v * v * (w * h_perp).sum(-1)
    lg1 = dyn.accel_gain * (w * h).sum(-1)
    return -torch.stack([lg0, lg1], -1), curvature + k1 * bdot + k2 * psi, b


def _is_bicycle(dyn) -> bool:
    from .dynamics import UnicycleBicycle

    return isinstance(dyn, UnicycleBicycle)


def _is_double_integrator(dyn) -> bool:
    from .dynamics import DoubleIntegrator

    return isinstance(dyn, DoubleIntegrator)


def _per_slot(values, mask):
    """``[A]`` per-agent values as ``[A, K]`` (one per slot of ``mask``)."""
    return np.ascontiguousarray(np.broadcast_to(values[:, None], mask.shape))


def bicycle_agent_distance(name: str, min_distance: float, margin_scale: float = 0.1, **kw) -> Barrier:
    """:func:`agent_distance` between DGPPO bicycles ``[px, py, cosθ, sinθ, v]`` (neighbours coast
    along their heading), relative degree 2, with closed-form rows for
    :class:`~hmarl_cbf.safety.dynamics.UnicycleBicycle` (autodiff otherwise)."""
    class_k = kw.get("class_k", "linear")
    base = agent_distance(name, min_distance, velocity=None, drift=bicycle_coasting_drift,
                          margin_scale=margin_scale, **kw)

    def analytic(x, y, shape, dyn, gains):
        if not _is_bicycle(dyn) or class_k != "linear":
            return None
        radius = min_distance * (1.0 + margin_scale * shape[..., 0])
        dp = x[..., :2] - y[..., :2]
        dv = x[..., 4:5] * x[..., 2:4] - y[..., 4:5] * y[..., 2:4]
        b = (dp * dp).sum(-1) - radius * radius
        bdot = 2.0 * (dp * dv).sum(-1)
        return _bicycle_rows(2.0 * dp, 2.0 * (dv * dv).sum(-1), bdot, b, x, dyn, gains)

    def compiled(dyn):
        if not _is_bicycle(dyn) or class_k != "linear":
            return None
        tg, ag = float(dyn.turn_gain), float(dyn.accel_gain)

        def rows(x, y, shape, gains, mask):
            radius = _per_slot(min_distance * (1.0 + margin_scale * shape[:, 0]), mask)
            return kernels.bicycle_distance_rows(x, y, radius, gains, mask, tg, ag)
        return rows

    base.analytic, base.compiled = analytic, compiled
    return base


def agent_distance(
    name: str,
    min_distance: float,
    position: tuple[int, int] = (0, 1),
    velocity: tuple[int, int] | None = (2, 3),
    relative_degree: int = 2,
    margin_scale: float = 0.1,
    drift: DriftFn | None = None,
    **kw,
) -> Barrier:
    """``b = ‖p_i − p_j‖² − (D (1 + margin_scale·φ))²`` to every neighbour ``j``.

    ``y`` is the neighbour's state in the ego's layout (positions at ``position``). Without an
    explicit ``drift`` the neighbour moves at its own constant velocity (entries ``velocity``).
    ``D = min_distance`` is the physical minimum (e.g. ``2r``); the learned ``φ`` only inflates it.
    """
    i, j = position

    def fn(x, y, shape):
        radius = min_distance * (1.0 + margin_scale * shape[..., 0])
        dx, dy = x[..., i] - y[..., i], x[..., j] - y[..., j]
        return dx * dx + dy * dy - radius * radius

    analytic = compiled = None
    if drift is None and velocity is not None:
        drift = _constant_velocity(position, velocity)
        if tuple(position) == (0, 1) and tuple(velocity) == (2, 3):
            class_k = kw.get("class_k", "linear")

            def analytic(x, y, shape, dyn, gains):
                radius = min_distance * (1.0 + margin_scale * shape[..., 0])
                return _double_integrator_distance_rows(x, y, radius, y[..., 2:4], dyn, gains, class_k,
                                                        relative_degree)

            def compiled(dyn):
                if not _is_double_integrator(dyn) or class_k != "linear" or relative_degree != 2:
                    return None
                gain, dt = float(dyn.accel_gain), float(dyn.dt)

                def rows(x, y, shape, gains, mask):
                    radius = _per_slot(min_distance * (1.0 + margin_scale * shape[:, 0]), mask)
                    return kernels.double_integrator_distance_rows(x, y, radius, True, gains, mask, gain, dt)
                return rows
    return Barrier(name, fn, relative_degree, True, 1, drift, n_shape_params=1,
                   shape_default=[kw.pop("margin_default", 0.5)], analytic=analytic,
                   compiled=compiled, **kw)


def circle_obstacle(name: str, agent_radius: float, position=(0, 1), relative_degree=2,
                    margin_scale: float = 0.1, **kw) -> Barrier:
    """``b = ‖p − c‖² − (ρ + r (1 + margin_scale·φ))²`` to static discs ``y = [cx, cy, ρ]``."""
    i, j = position

    def fn(x, y, shape):
        radius = y[..., 2] + agent_radius * (1.0 + margin_scale * shape[..., 0])
        dx, dy = x[..., i] - y[..., 0], x[..., j] - y[..., 1]
        return dx * dx + dy * dy - radius * radius

    analytic = compiled = None
    if tuple(position) == (0, 1):
        class_k = kw.get("class_k", "linear")

        def analytic(x, y, shape, dyn, gains):
            radius = y[..., 2] + agent_radius * (1.0 + margin_scale * shape[..., 0])
            return _double_integrator_distance_rows(x, y, radius, torch.zeros_like(x[..., 2:4]), dyn,
                                                    gains, class_k, relative_degree)

        def compiled(dyn):
            if not _is_double_integrator(dyn) or class_k != "linear" or relative_degree != 2:
                return None
            gain, dt = float(dyn.accel_gain), float(dyn.dt)

            def rows(x, y, shape, gains, mask):
                radius = np.ascontiguousarray(y[..., 2] + agent_radius * (1.0 + margin_scale * shape[:, :1]))
                return kernels.double_integrator_distance_rows(x, y, radius, False, gains, mask, gain, dt)
            return rows
    return Barrier(name, fn, relative_degree, True, 1, None, n_shape_params=1,
                   shape_default=[kw.pop("margin_default", 0.5)], analytic=analytic,
                   compiled=compiled, **kw)


def halfspace(name: str, agent_radius: float, position=(0, 1), relative_degree=2,
              margin_scale: float = 0.1, **kw) -> Barrier:
    """``b = n·p − o − r (1 + margin_scale·φ)`` for static half-planes ``y = [nx, ny, o]``.

    With ``n`` the outward unit normal at the point of a convex obstacle closest to the agent,
    ``b ≥ 0`` implies the exact distance to the obstacle is at least the agent radius.
    """
    i, j = position

    def fn(x, y, shape):
        margin = agent_radius * (1.0 + margin_scale * shape[..., 0])
        return y[..., 0] * x[..., i] + y[..., 1] * x[..., j] - y[..., 2] - margin

    analytic = compiled = None
    if tuple(position) == (0, 1):
        class_k = kw.get("class_k", "linear")

        def analytic(x, y, shape, dyn, gains):
            from .dynamics import DoubleIntegrator

            if class_k != "linear" or relative_degree != 2:
                return None
            n = y[..., :2]
            b = fn(x, y, shape)
            if _is_bicycle(dyn):
                bdot = x[..., 4] * (n * x[..., 2:4]).sum(-1)
                return _bicycle_rows(n, torch.zeros_like(b), bdot, b, x, dyn, gains)
            if not isinstance(dyn, DoubleIntegrator):
                return None
            bdot = (n * x[..., 2:4]).sum(-1)
            k1, k2 = gains[..., 0], gains[..., 1]
            return -dyn.accel_gain * n, k1 * bdot + k2 * (bdot + k1 * b), b

        def compiled(dyn):
            if class_k != "linear" or relative_degree != 2:
                return None
            if _is_bicycle(dyn):
                tg, ag = float(dyn.turn_gain), float(dyn.accel_gain)
                kernel = lambda x, y, m, g, mask: kernels.bicycle_halfspace_rows(x, y, m, g, mask, tg, ag)  # noqa: E731
            elif _is_double_integrator(dyn):
                ag = float(dyn.accel_gain)
                kernel = lambda x, y, m, g, mask: kernels.double_integrator_halfspace_rows(x, y, m, g, mask, ag)  # noqa: E731
            else:
                return None
            return lambda x, y, shape, gains, mask: kernel(
                x, y, np.ascontiguousarray(agent_radius * (1.0 + margin_scale * shape[:, 0])), gains, mask)
    return Barrier(name, fn, relative_degree, True, 1, None, n_shape_params=1,
                   shape_default=[kw.pop("margin_default", 0.5)], analytic=analytic,
                   compiled=compiled, **kw)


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

    return Barrier(name, fn, 1, True, 1, _constant_velocity((0, 1), (2, 3)), n_shape_params=1,
                   shape_default=[kw.pop("radius_growth_default", 0.5)], **kw)


def _frenet_rates(x, dyn):
    """``(ṗ, ḋ)`` of the Frenet bicycle ``[p, d, ψ, v, κ]``."""
    d, psi, v, kappa = x[..., 1], x[..., 2], x[..., 3], x[..., 4]
    return v * torch.cos(psi) / (1.0 - d * kappa), v * torch.sin(psi)


def _require_frenet_linear(name: str, family: str, dyn, class_k: str) -> None:
    """The configuration error of a family that exists for the Frenet bicycle with a linear class-K only."""
    if not _is_frenet(dyn) or class_k != "linear":
        raise ValueError(f"barrier {name!r}: {family} needs FrenetBicycle dynamics and a linear class-K function, "
                         f"got {type(dyn).__name__} and {class_k!r}")


def _is_frenet(dyn) -> bool:
    from .dynamics import FrenetBicycle

    return isinstance(dyn, FrenetBicycle)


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

    def analytic(x, y, shape, dyn, gains):
        if not _is_frenet(dyn) or class_k != "linear":
            return None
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

    def compiled(dyn):
        if not _is_frenet(dyn) or class_k != "linear":
            return None
        wheelbase = float(dyn.wheelbase)
        return lambda x, y, shape, gains, mask: kernels.frenet_ellipse_rows(x, y, gains, mask, longitudinal_margin,
                                                                    lateral_margin, q, f_p, f_d, wheelbase)

    kw.setdefault("learned_orders", (1,))
    key = ("frenet_ellipse", longitudinal_margin, lateral_margin, power, across_share, class_k, kw.get("share", 1.0),
           tuple(kw["learned_orders"]))
    return Barrier(name, fn, 2, True, 1, _constant_velocity((0, 1), (2, 3)), analytic=analytic, compiled=compiled,
                   fuse_key=key, **kw)


def corridor(name: str, index: int = 1, lower: float | None = None, upper: float | None = None,
             relative_degree: int = 2, **kw) -> Barrier:
    """Keep one state coordinate inside ``[lower, upper]``: ``b = [upper − x_k, x_k − lower]``.

    Bounds given as numbers are fixed; a bound given as ``None`` is read per agent from the
    family's context ``y = [lower, upper]`` (e.g. the distances to the drivable road edges).
    For the Frenet bicycle with ``index = 1`` this is the road boundary ``|d| ≤ c`` of paper
    eq. ``road_boundary``; for the double integrator it keeps an agent inside the arena.
    """

    def fn(x, y, shape):
        lo = y[..., 0] if lower is None else lower
        hi = y[..., 1] if upper is None else upper
        return torch.stack([hi - x[..., index], x[..., index] - lo], dim=-1)

    class_k = kw.get("class_k", "linear")

    def analytic(x, y, shape, dyn, gains):
        """Position coordinate under the double integrator (``b̈ = ∓ g u_k``) or the bicycle."""
        from .dynamics import DoubleIntegrator

        if index not in (0, 1) or class_k != "linear" or relative_degree != 2:
            return None
        b = fn(x, y, shape)  # [..., 2]
        if _is_frenet(dyn) and index == 1:
            # b̈ of (hi − d) is −(a sinψ + v cosψ ψ̇), ψ̇ = v ω / L − κ ṗ
            psi, v, kappa = x[..., 2], x[..., 3], x[..., 4]
            p_dot, d_dot = _frenet_rates(x, dyn)
            sign = x.new_tensor([-1.0, 1.0])  # upper, lower
            bdot = sign * d_dot.unsqueeze(-1)
            lf = sign * (-(v * torch.cos(psi) * kappa * p_dot)).unsqueeze(-1)
            lg = sign.unsqueeze(-1) * torch.stack([v * v * torch.cos(psi) / dyn.wheelbase, torch.sin(psi)], -1
                                                  ).unsqueeze(-2)
            k1, k2 = gains[..., 0], gains[..., 1]
            return -lg, lf + k1 * bdot + k2 * (bdot + k1 * b), b
        if _is_bicycle(dyn):
            w = x.new_zeros(*b.shape, 2)
            w[..., 0, index], w[..., 1, index] = -1.0, 1.0
            vk = x[..., 4] * x[..., 2 + index]
            return _bicycle_rows(w, torch.zeros_like(b), torch.stack([-vk, vk], -1), b, x, dyn, gains)
        if not isinstance(dyn, DoubleIntegrator):
            return None
        v = x[..., 2 + index]
        bdot = torch.stack([-v, v], -1)
        k1, k2 = gains[..., 0], gains[..., 1]
        G = x.new_zeros(*b.shape, 2)
        G[..., 0, index] = dyn.accel_gain
        G[..., 1, index] = -dyn.accel_gain
        return G, k1 * bdot + k2 * (bdot + k1 * b), b

    def compiled(dyn):
        """The Frenet bicycle's rows on ``d`` (the road boundary); position coordinates under the
        double integrator or DGPPO's bicycle."""
        if class_k != "linear" or relative_degree != 2 or index not in (0, 1):
            return None
        if _is_frenet(dyn) and index == 1:
            wheelbase = float(dyn.wheelbase)
            kernel = lambda x, bounds, g, mask: kernels.frenet_corridor_rows(x, bounds, g, mask, wheelbase)  # noqa: E731
        elif _is_bicycle(dyn):
            tg, ag = float(dyn.turn_gain), float(dyn.accel_gain)
            kernel = lambda x, bounds, g, mask: kernels.bicycle_corridor_rows(x, bounds, index, g, mask, tg, ag)  # noqa: E731
        elif _is_double_integrator(dyn):
            ag = float(dyn.accel_gain)
            kernel = lambda x, bounds, g, mask: kernels.double_integrator_corridor_rows(x, bounds, index, g, mask, ag)  # noqa: E731
        else:
            return None

        def rows(x, y, shape, gains, mask):
            bounds = np.empty((x.shape[0], 2))
            bounds[:, 0] = y[:, 0] if lower is None else lower
            bounds[:, 1] = y[:, 1] if upper is None else upper
            return kernel(x, bounds, gains, mask)
        return rows

    return Barrier(name, fn, relative_degree, False, 2, None, analytic=analytic, compiled=compiled, **kw)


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

    class_k = kw.get("class_k", "linear")

    def analytic(x, y, shape, dyn, gains):
        _require_frenet_linear(name, "frenet_path_corridor", dyn, class_k)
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

    def compiled(dyn):
        if not _is_frenet(dyn) or class_k != "linear":
            return None  # the analytic rows raise the configuration error
        wheelbase = float(dyn.wheelbase)
        return lambda x, y, shape, gains, mask: kernels.frenet_path_corridor_rows(x, y, gains, mask, recovery,
                                                                                   wheelbase)

    kw.setdefault("learned_orders", (1,))
    return Barrier(name, fn, 2, False, 2, None, analytic=analytic, compiled=compiled, **kw)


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

    def analytic(x, y, shape, dyn, gains):
        if not _is_frenet(dyn) or not frenet_rows:
            return None
        b = fn(x, y, shape)  # ḃ = s ṗ − a: the row −ḃ ≤ α b reads a ≤ α b + s ṗ
        G = torch.zeros(*b.shape, 2, dtype=x.dtype, device=x.device)
        G[..., 1] = 1.0
        h = gains[..., 0] * b
        if y.shape[-1] >= 3:
            h = h + (y[..., 1] * _frenet_rates(x, dyn)[0]).unsqueeze(-1)
        return G, h, b

    def compiled(dyn):
        if not _is_frenet(dyn) or not frenet_rows:
            return None

        def rows(x, y, shape, gains, mask):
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
        return rows

    kw.setdefault("learned_orders", ())
    kw.setdefault("as_bounds", True)
    return Barrier(name, fn, 1, False, 1, None, analytic=analytic, compiled=compiled, **kw)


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

    class_k = kw.get("class_k", "linear")

    def analytic(x, y, shape, dyn, gains):
        _require_frenet_linear(name, "frenet_heading_limit", dyn, class_k)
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

    def compiled(dyn):
        if not _is_frenet(dyn) or class_k != "linear":
            return None  # the analytic rows raise the configuration error
        wheelbase = float(dyn.wheelbase)

        def rows(x, y, shape, gains, mask):
            offset = np.zeros(x.shape[0]) if y is None else np.ascontiguousarray(y[:, 0])
            steer = np.full(x.shape[0], np.inf) if y is None or y.shape[1] < 2 else np.ascontiguousarray(y[:, 1])
            return kernels.frenet_heading_rows(x, offset, steer, gains, mask, limit, recovery, steer_share, wheelbase)
        return rows

    kw.setdefault("learned_orders", ())
    kw.setdefault("as_bounds", True)
    return Barrier(name, fn, 1, False, 2, None, analytic=analytic, compiled=compiled, **kw)
