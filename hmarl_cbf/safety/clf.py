"""Control Lyapunov functions for reference tracking (soft constraints with slack).

A :class:`CLF` is ``V(x, target) ≥ 0`` with ``V = 0`` on the target; the safety QP asks
``L_f V + L_g V u + φ_v V ≤ e`` with a slack ``e`` penalised by ``½ φ_e e²``.
Shapes: ``x [..., nx]``, ``target [..., target_dim]``, ``V [...]``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from . import compiled as kernels


@dataclass
class CLF:
    """One CLF of the safety QP.

    Attributes:
        name: unique name (parameter names ``clf/<name>/rate`` and ``clf/<name>/slack``).
        fn: ``V(x, target) -> [...]``.
        target_dim: size of the target vector the skill provides.
        rate_default, slack_weight_default: defaults of ``φ_v`` and ``φ_e`` in ``(0, φ_max]``.
        grad: optional closed form ``(x, target) -> (V [...], ∇_x V [..., nx])``; then the Lie
            derivatives are ``∇V·f`` and ``∇V·g`` without autodiff (tested against it).
        compiled_grad: optional numpy form of ``grad`` for rollouts (contract in
            :mod:`.compiled`), tested against it.
    """

    name: str
    fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
    target_dim: int
    rate_default: float = 1.0
    slack_weight_default: float = 1.0
    grad: Callable | None = None
    compiled_grad: Callable | None = None


def state_tracking(name: str, indices: Sequence[int], **kw) -> CLF:
    """``V = ½ ‖x[indices] − target‖²``: velocity-vector tracking for the double integrator
    (``indices = (2, 3)``), speed tracking (``(4,)`` for DGPPO's bicycle, ``(3,)`` for the Frenet
    bicycle, paper eq. ``vclf``) or heading tracking (``(2,)``, paper eq. ``vpsi``)."""
    idx = list(indices)

    def fn(x, target):
        e = x[..., idx] - target
        return 0.5 * (e * e).sum(-1)

    def grad(x, target):
        e = x[..., idx] - target
        dv = torch.zeros_like(x)
        dv[..., idx] = e
        return 0.5 * (e * e).sum(-1), dv

    idx_np = np.array(idx, dtype=np.int64)
    compiled_grad = lambda x, t: kernels.state_tracking_grad(x, t, idx_np)  # noqa: E731
    return CLF(name, fn, len(idx), grad=grad, compiled_grad=compiled_grad, **kw)


def velocity_vector_tracking_bicycle(name: str, **kw) -> CLF:
    """``V = ½ ‖v [cosθ, sinθ] − v_des‖²`` for DGPPO's bicycle ``[px, py, cosθ, sinθ, v]``:
    tracks speed and heading with one CLF (the paper's LiDAR-suite choice)."""

    def fn(x, target):
        vx, vy = x[..., 4] * x[..., 2], x[..., 4] * x[..., 3]
        return 0.5 * ((vx - target[..., 0]) ** 2 + (vy - target[..., 1]) ** 2)

    return CLF(name, fn, 2, compiled_grad=kernels.velocity_vector_bicycle_grad, **kw)


def lateral_heading_tracking(name: str, gain: float = 0.3, max_heading: float = 0.35, gain_in_target: bool = False,
                             scale: float = 1.0, scale_in_target: bool = False, **kw) -> CLF:
    """Heading CLF of paper eq. ``vpsi`` for the Frenet bicycle ``[p, d, ψ, v, κ]``:
    ``V = ½ ((ψ − ψ_des) / σ)²`` with the desired heading a smooth function of the lateral error,
    ``ψ_des = ψ_max tanh(k (d_T − d) / ψ_max)`` (paper: ``ψ_des = f(e)``); the target is the
    lateral position ``d_T`` [m] (0: keep the lane centre; ± a lane width: change lanes).
    ``gain_in_target``: the target is ``[d_T, k]``, the gain ``k`` [rad/m] per agent (held over
    the step, like the target), instead of the constant ``gain``. ``scale`` ``σ`` [rad]: the
    heading error that counts as one (the slack's price is per unit of ``V̇``; in radians, an
    error of a few hundredths was cheaper to keep than to steer away); ``scale_in_target`` (with
    ``gain_in_target``): the target is ``[d_T, k, σ]``, the scale per agent."""
    if scale <= 0:
        raise ValueError(f"CLF {name!r}: scale must be > 0, got {scale}")
    if scale_in_target and not gain_in_target:
        raise ValueError(f"CLF {name!r}: scale_in_target needs gain_in_target (the target is [d_T, k, scale])")

    def gain_of(target):
        return target[..., 1] if gain_in_target else gain

    def scale_of(target):
        return target[..., 2] if scale_in_target else scale

    def fn(x, target):
        psi_des = max_heading * torch.tanh(gain_of(target) * (target[..., 0] - x[..., 1]) / max_heading)
        return 0.5 * ((x[..., 2] - psi_des) / scale_of(target)) ** 2

    def grad(x, target):
        k, sigma = gain_of(target), scale_of(target)
        t = torch.tanh(k * (target[..., 0] - x[..., 1]) / max_heading)
        e = (x[..., 2] - max_heading * t) / sigma
        dv = torch.zeros_like(x)
        dv[..., 1] = e * k * (1.0 - t * t) / sigma  # ∂ψ_des/∂d = −k (1 − tanh²)
        dv[..., 2] = e / sigma
        return 0.5 * e * e, dv

    compiled_grad = lambda x, t: kernels.lateral_heading_grad(x, t, gain, max_heading, scale)  # noqa: E731
    dim = 3 if scale_in_target else 2 if gain_in_target else 1
    return CLF(name, fn, dim, grad=grad, compiled_grad=compiled_grad, **kw)
