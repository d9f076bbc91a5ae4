"""The low level learned through the QP (``low_level_gradient = through_qp``; paper Algorithm 1's
last step, the KKT derivatives of eqs. ``par_deriv`` and ``par_deriv_2``).

The low-level policy is a Gaussian over *controls*, centred on the QP's solution:

    a ~ N(u*(φ(o)), diag σ²),   σ = exp(log_std) · (u_ub − u_lb) / 2,

where ``φ(o)`` are the network's QP parameters (no noise on them) and ``u*`` the safety
layer's solution of the QP they define. An exploring sample ``a`` may break a CBF, so what the
env executes is ``u = certify(a)``: the control closest to ``a`` that satisfies every CBF, with
``φ``'s barrier gains (:meth:`~hmarl_cbf.safety.SafetyLayer.certify`). Every executed control is
certified, exploration included.

PPO's action is ``a``; certification is part of the env's transition, as action clipping is in
common PPO code. Its log-probability is therefore the Gaussian's, ``log N(a; u*(φ(o)), σ²)``,
and the gradient of the clipped objective reaches the network through ``u*``: the QP solve's
KKT backward (:func:`~hmarl_cbf.qp.solve_qp`), then ``spec.squash``. Greedy evaluation executes
``u*(φ(o))`` itself. With ``score`` the Gaussian is over the QP parameters instead, and the QP
is part of the env (no gradient through it).

Off-policy (SAC), the policy stays a Gaussian over the QP parameters and every executed control
is the QP's solution ``u*(φ)``; with ``through_qp`` the critics take that certified control
(:func:`unit_control`) instead of the parameters, and the actor's loss differentiates
``Q(o, u*(φ(o)))`` through the QP.

Functions of ``[B, N, ·]`` batches; the update calls them with ``[M, 1, ·]`` agent-steps.
"""

from __future__ import annotations

import math

import torch

LOG_SQRT_2PI_E = 0.5 * math.log(2 * math.pi * math.e)


def _box(layer, inputs) -> tuple[torch.Tensor, torch.Tensor]:
    """``(centre, half-width) [B, N, nu]`` of each agent's control box (``(0, 1)`` where a bound
    is infinite)."""
    lb, ub = layer.control_box(inputs)
    bounded = torch.isfinite(lb) & torch.isfinite(ub) & (ub > lb)
    return (torch.where(bounded, 0.5 * (ub + lb), torch.zeros_like(lb)),
            torch.where(bounded, 0.5 * (ub - lb), torch.ones_like(lb)))


def control_std(layer, inputs, log_std: torch.Tensor) -> torch.Tensor:
    """``σ [B, N, nu]``: ``exp(log_std [nu])`` in units of the half-width of each agent's control box."""
    half = _box(layer, inputs)[1]
    return log_std.exp().to(half) * half


def explore(layer, inputs, phi: torch.Tensor, log_std: torch.Tensor, generator: torch.Generator | None = None):
    """One exploring step: ``(u [B, N, nu], SafetyInfo, a [B, N, nu], log π(a) [B, N])``; ``u`` is
    ``a`` certified, the info is the certification's (the executed control's)."""
    u_star, _ = layer(inputs, phi)
    std = control_std(layer, inputs, log_std).to(u_star)
    a = u_star + std * torch.randn(u_star.shape, generator=generator, dtype=u_star.dtype, device=u_star.device)
    u, info = layer.certify(inputs, a, phi)
    return u, info, a, gaussian_log_prob(a, u_star, std)


def log_prob(layer, inputs, phi: torch.Tensor, a: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
    """``log N(a; u*(φ), σ²)`` summed over controls, ``[B, N]``: differentiable in ``φ`` (through
    the QP) and in ``log_std``."""
    u_star, _ = layer(inputs, phi)
    return gaussian_log_prob(a.to(u_star), u_star, control_std(layer, inputs, log_std).to(u_star))


def entropy(layer, inputs, log_std: torch.Tensor) -> torch.Tensor:
    """Entropy of the control Gaussian, ``[B, N]``."""
    return (control_std(layer, inputs, log_std).log() + LOG_SQRT_2PI_E).sum(-1)


def unit_control(layer, inputs, u: torch.Tensor) -> torch.Tensor:
    """``u [B, N, nu]`` mapped to ``[−1, 1]`` by each agent's control box (as it is where a
    bound is infinite): the off-policy critics' control input."""
    mid, half = _box(layer, inputs)
    return (u - mid.to(u)) / half.to(u)


def gaussian_log_prob(a: torch.Tensor, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """Diagonal Gaussian log-density, summed over the last dim."""
    z = (a - mean) / std
    return (-0.5 * z * z - std.log() - 0.5 * math.log(2 * math.pi)).sum(-1)
