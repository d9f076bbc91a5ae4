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


def _time_derivative(fn, x, y, dyn: ControlAffineDynamics, drift: DriftFn | None):
    """``d/dt fn(x, y)`` along the drift of both, as a function of ``(x, y)``."""
    if y is None:
        return lambda x_, y_: jvp(lambda a: fn(a, None), (x_,), (dyn.f(x_),))[1]

    def derivative(x_, y_):
        yd = drift(y_) if drift is not None else torch.zeros_like(y_)
        return jvp(fn, (x_, y_), (dyn.f(x_), yd))[1]

    return derivative


def lie_derivatives(fn, x, y, dyn: ControlAffineDynamics, drift: DriftFn | None):
    """Value, ``L_f fn`` and ``L_g fn`` of a scalar batched function.

    Returns ``(value [...], lf [...], lg [..., nu])``; ``lf`` includes the other object's
    drift, ``lg`` only the ego's control columns.
    """
    x = x.contiguous()
    y = y.contiguous() if y is not None else None
    if y is None:
        value, lf = jvp(lambda a: fn(a, None), (x,), (dyn.f(x),))
    else:
        yd = drift(y) if drift is not None else torch.zeros_like(y)
        value, lf = jvp(fn, (x, y), (dyn.f(x), yd))
    g = dyn.g(x)
    lg = []
    for c in range(g.shape[-1]):
        if y is None:
            lg.append(jvp(lambda a: fn(a, None), (x,), (g[..., c],))[1])
        else:
            lg.append(jvp(fn, (x, y), (g[..., c], torch.zeros_like(y)))[1])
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
    bdot = _time_derivative(barrier, x, y, dyn, drift)

    def psi1(x_, y_):
        return bdot(x_, y_) + alphas[0](barrier(x_, y_))

    psi, lf, lg = lie_derivatives(psi1, x, y, dyn, drift)
    return -lg, lf + alphas[1](psi), barrier(x, y)


def clf_rows(V, x: torch.Tensor, target: torch.Tensor, dyn: ControlAffineDynamics, rate):
    """Row of the soft CLF condition ``L_f V + L_g V u + η(V) ≤ e`` (paper eq. ``CLF``).

    Args:
        V: ``V(x, target) -> [...]`` (target held constant).
        rate: ``η`` as a function of ``V`` (e.g. ``φ_v · V``).

    Returns:
        ``lg [..., nu]`` and ``rhs [...]`` such that the row reads ``lg·u − e ≤ rhs``; and ``V``.
    """
    value, lf, lg = lie_derivatives(lambda a, _: V(a, target), x, None, dyn, None)
    return lg, -(lf + rate(value)), value
