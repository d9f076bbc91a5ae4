"""The safety layer's infeasibility policy, in one place: relax, then fall back.

1. The hard QP (:class:`~.assembly.AssembledQP`) is solved.
2. Where its hard rows conflict, the same QP with every relaxable CBF row softened by one shared
   slack ``σ ≥ 0`` costing ``½ ρ σ²`` (the smallest violation the controls allow; never the CLF
   rows, which have slacks of their own): :func:`~hmarl_cbf.qp.relaxable.solve_relaxable`.
3. Where even that fails (non-finite features, or a non-relaxable family alone admits no
   control), the dynamics model's emergency ``fallback_control``, clipped into the bounds.

Every agent's outcome is flagged (``status``, ``relaxed``, ``fallback``); nothing is NaN.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..qp import QPStatus, solve_relaxable
from ..qp.relaxable import HardSolve
from .assembly import AssembledQP
from .dynamics import ControlAffineDynamics


@dataclass
class Outcome:
    """Flat ``[A, ...]`` torch results of :func:`solve_with_policy`."""

    z: torch.Tensor  # [A, n] controls and CLF slacks
    status: torch.Tensor  # [A] int8 QPStatus of the hard QP
    relaxed: torch.Tensor  # [A] bool
    fallback: torch.Tensor  # [A] bool
    relaxation: torch.Tensor  # [A] σ


def _torch(a, dtype=None) -> torch.Tensor:
    if isinstance(a, np.ndarray):
        a = torch.from_numpy(a)
    return a.to(dtype) if dtype is not None else a


def solve_with_policy(qp: AssembledQP, dynamics: ControlAffineDynamics, x: torch.Tensor, relax_weight: float,
                      method: str, hard_solve: HardSolve | None = None) -> Outcome:
    """Steps 1–3 for the flat states ``x [A, nx]`` (torch, the layer's dtype)."""
    sol = solve_relaxable(qp.H, qp.F, qp.G, qp.h, qp.lb, qp.ub, qp.relax, relax_weight, method=method,
                          bound_rows=qp.bound_rows, hard_solve=hard_solve)
    dtype = x.dtype
    fallback = (sol.status != QPStatus.OPTIMAL) & ~sol.relaxed  # (numpy or torch, as the solve's)
    z = _torch(sol.x)  # in the solve's dtype (float64 on the compiled path) until the end
    if fallback.any():
        nu = dynamics.control_dim
        idx = _torch(fallback).nonzero().squeeze(-1)
        lb, ub = _torch(qp.lb, z.dtype)[idx, :nu], _torch(qp.ub, z.dtype)[idx, :nu]
        # a fallback computed from a broken (NaN) state: zero control
        u_fb = torch.nan_to_num(dynamics.fallback_control(x[idx].to(z.dtype)), nan=0.0, posinf=0.0, neginf=0.0)
        u_fb = torch.maximum(torch.minimum(u_fb, ub), lb)
        z = z.index_put((idx,), torch.cat([u_fb, u_fb.new_zeros(idx.numel(), z.shape[1] - nu)], -1))
    return Outcome(z.to(dtype), _torch(sol.status), _torch(sol.relaxed), _torch(fallback),
                   _torch(sol.relaxation, dtype))
