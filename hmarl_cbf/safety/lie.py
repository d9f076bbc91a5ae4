"""Lie derivatives and the CBF / HOCBF / CLF rows of the safety QP, by forward-mode autodiff.

A barrier is a batched function ``b(x, y)`` of the ego state ``x [..., nx]`` and of another
object's state ``y [..., ny]`` (a neighbour, an obstacle, or nothing) whose motion is
``ẏ = drift(y)`` (zero for static obstacles; other agents are assumed to apply zero control).
Time derivatives along the ego drift ``f`` and the control columns of ``g`` are Jacobian-vector
products (``torch.func.jvp``), so any smooth barrier and any control-affine model work without
hand-written derivatives, and gradients w.r.t. learned parameters flow through them.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch.func import jvp

from .dynamics import ControlAffineDynamics

BarrierFn = Callable[[torch.Tensor, torch.Tensor | None], torch.Tensor]
DriftFn = Callable[[torch.Tensor], torch.Tensor]


def _along(fn, x, y, tx, ty):
    """``(fn(x, y), d/dε fn(x + ε tx, y + ε ty))``; ``y``/``ty`` may be None (no other object)."""
    if y is None:
        return jvp(lambda a: fn(a, None), (x,), (tx,))
    return jvp(fn, (x, y), (tx, ty))


def _ydot(y, drift: DriftFn | None):
    """The other object's velocity ``ẏ`` (zero when static, None when there is none)."""
    if y is None:
        return None
    return drift(y) if drift is not None else torch.zeros_like(y)


def _time_derivative(fn, dyn: ControlAffineDynamics, drift: DriftFn | None):
    """``d/dt fn(x, y)`` along the drift of both, as a function of ``(x, y)``."""
    return lambda x_, y_: _along(fn, x_, y_, dyn.f(x_), _ydot(y_, drift))[1]


def lie_derivatives(fn, x, y, dyn: ControlAffineDynamics, drift: DriftFn | None):
    """Value, ``L_f fn`` and ``L_g fn`` of a scalar batched function.

    Returns ``(value [...], lf [...], lg [..., nu])``; ``lf`` includes the other object's
    drift, ``lg`` only the ego's control columns.
    """
    x = x.contiguous()
    y = y.contiguous() if y is not None else None
    value, lf = _along(fn, x, y, dyn.f(x), _ydot(y, drift))
    g = dyn.g(x)
    still = None if y is None else torch.zeros_like(y)
    lg = [_along(fn, x, y, g[..., c], still)[1] for c in range(g.shape[-1])]
    return value, lf, torch.stack(lg, dim=-1)


def cbf_rows(
    barrier: BarrierFn,
    x: torch.Tensor,
    y: torch.Tensor | None,
    dyn: ControlAffineDynamics,
    drift: DriftFn | None,
    relative_degree: int,
    alphas: list[Callable[[torch.Tensor], torch.Tensor]],
):
    """Rows ``G u ≤ h`` of a (high-order) CBF condition (paper eqs. ``cbf_condition``, ``HOCBF``).

    Degree 1: ``L_f b + L_g b u + α₁(b) ≥ 0``. Degree 2: with ``ψ₁ = ḃ + α₁(b)``,
    ``L_f ψ₁ + L_g ψ₁ u + α₂(ψ₁) ≥ 0`` (``L_g b = 0`` is assumed, as relative degree 2 means).

    Args:
        barrier: ``b(x, y) -> [...]``; x ``[..., nx]``; y ``[..., ny]`` or None.
        alphas: ``relative_degree`` class-K functions (gains already bound), ``α(v) -> v``-shaped.

    Returns:
        ``G [..., nu]``, ``h [...]``, ``b [...]`` (the barrier value itself).
    """
    if relative_degree not in (1, 2):
        raise ValueError(f"relative_degree must be 1 or 2, got {relative_degree}")
    if relative_degree == 1:
        b, lf, lg = lie_derivatives(barrier, x, y, dyn, drift)
        return -lg, lf + alphas[0](b), b
    bdot = _time_derivative(barrier, dyn, drift)

    def psi1(x_, y_):
        return bdot(x_, y_) + alphas[0](barrier(x_, y_))

    psi, lf, lg = lie_derivatives(psi1, x, y, dyn, drift)
    return -lg, lf + alphas[1](psi), barrier(x, y)


def clf_rows(V, x: torch.Tensor, target: torch.Tensor, dyn: ControlAffineDynamics, rate, grad=None):
    """Row of the soft CLF condition ``L_f V + L_g V u + η(V) ≤ e`` (paper eq. ``CLF``).

    Args:
        V: ``V(x, target) -> [...]`` (target held constant).
        rate: ``η`` as a function of ``V`` (e.g. ``φ_v · V``).
        grad: optional ``(x, target) -> (V, ∇_x V)`` (closed form instead of autodiff).

    Returns:
        ``lg [..., nu]`` and ``rhs [...]`` such that the row reads ``lg·u − e ≤ rhs``; and ``V``.
    """
    if grad is not None:
        value, dv = grad(x, target)
        lf = (dv * dyn.f(x)).sum(-1)
        lg = (dv.unsqueeze(-1) * dyn.g(x)).sum(-2)
    else:
        value, lf, lg = lie_derivatives(lambda a, _: V(a, target), x, None, dyn, None)
    return lg, -(lf + rate(value)), value
