"""Relaxable QPs: solve each problem; where its hard rows admit no point, solve it again with
the rows flagged ``relax`` softened by one shared slack ``σ ≥ 0`` costing ``½ ρ σ²``.

This is the solve behind the safety layer's infeasibility policy, and the one place that
chooses its path (:func:`solver_path`):

- ``"compiled"`` (CPU, no autograd; rollouts): both solves in one compiled pass
  (:func:`.active_set.solve_relaxable`), numpy in and out;
- ``"compiled+implicit"`` (CPU with gradients) and ``"torch"`` (elsewhere): the hard QP by
  :func:`~hmarl_cbf.qp.solve_qp` (or a caller's own hard solve), then the relaxed QP of the
  problems it leaves unsolved, both differentiable.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from . import active_set
from .layer import Method, needs_grad, solve_qp, uses_active_set
from .status import QPStatus

Path = Literal["compiled", "compiled+implicit", "torch"]

#: ``hard_solve(H, F, G, h, lb, ub) -> (x [B, n], status [B])``: a caller's own solve of the hard QP.
HardSolve = Callable[..., tuple[torch.Tensor, torch.Tensor]]


@dataclass
class RelaxableSolution:
    """Result of :func:`solve_relaxable` (numpy arrays on the compiled path, else tensors).

    Attributes:
        x: ``[B, n]`` the hard QP's solution, the relaxed one where ``relaxed``; where neither is
            solved, a finite point within the bounds (the unconstrained minimiser, clipped).
        status: ``[B]`` int8 :class:`QPStatus` of the hard QP.
        relaxed: ``[B]`` bool, the relaxed QP gave ``x``.
        relaxation: ``[B]`` its slack ``σ`` (0 elsewhere).
    """

    x: torch.Tensor | np.ndarray
    status: torch.Tensor | np.ndarray
    relaxed: torch.Tensor | np.ndarray
    relaxation: torch.Tensor | np.ndarray


def solver_path(method: Method, *tensors) -> Path:
    """The path :func:`solve_relaxable` (and :func:`~hmarl_cbf.qp.solve_qp`) takes for these
    inputs: ``"compiled"`` without autograd on the CPU, ``"compiled+implicit"`` with gradients
    there (compiled forward, implicit KKT backward), ``"torch"`` for the torch methods."""
    if not uses_active_set(method, *tensors):
        return "torch"
    return "compiled+implicit" if needs_grad(*tensors) else "compiled"


def fold_bound_rows(lb: torch.Tensor, ub: torch.Tensor, G: torch.Tensor, h: torch.Tensor):
    """Tighten ``lb, ub [B, n]`` by rows ``G u ≤ h [B, M, n]`` that each involve one variable.

    Returns ``(lb', ub', crossed [B])``; ``crossed`` marks problems whose bounds became empty,
    or with a row no variable changes that is violated (``G = 0``, ``h < 0``): their hard QP is
    infeasible. Differentiable through the min / max.
    """
    if G.shape[1] == 0:
        return lb, ub, torch.zeros(lb.shape[0], dtype=torch.bool, device=lb.device)
    nonzero = G != 0
    ratio = h.unsqueeze(-1) / torch.where(nonzero, G, torch.ones_like(G))  # [B, M, n]
    inf = torch.full_like(ratio, torch.inf)
    ub = torch.minimum(ub, torch.where(G > 0, ratio, inf).amin(1))
    lb = torch.maximum(lb, torch.where(G < 0, ratio, -inf).amax(1))
    stuck = (~nonzero.any(-1) & (h < 0)).any(-1)
    return lb, ub, (lb > ub).any(-1) | stuck


def solve_relaxable(H, F, G, h, lb, ub, relax, relax_weight: float, *, method: Method = "auto",
                    bound_rows: int = 0, hard_solve: HardSolve | None = None) -> RelaxableSolution:
    """Solve ``min ½ aᵀHa + Fᵀa  s.t.  G a ≤ h,  lb ≤ a ≤ ub``; where that fails, the same with
    every row flagged in ``relax`` written ``g·a − σ ≤ h`` and ``½ relax_weight σ²`` added.

    Args:
        H ``[B, n, n]``, F ``[B, n]``, G ``[B, M, n]``, h ``[B, M]`` (``+inf``: row unused),
        lb, ub ``[B, n]`` (``∓inf``: unbounded): float64 numpy arrays (the compiled path; see
            :mod:`hmarl_cbf.safety.assembly`) or tensors (dispatched by :func:`solver_path`).
        relax: ``[M]`` bool (numpy), the rows the relaxation softens.
        bound_rows: the last ``bound_rows`` rows each involve one variable; the torch path folds
            them into the bounds for the hard QP (:func:`fold_bound_rows`).
        hard_solve: the torch paths' solve of the hard QP (default :func:`solve_qp`), given the
            folded bounds and the other rows.
    """
    if isinstance(H, np.ndarray):
        x, status, relaxed, sigma = active_set.solve_relaxable(H, F, G, h, lb, ub, relax, relax_weight)
        return RelaxableSolution(x, status, relaxed, sigma)
    if solver_path(method, H, F, G, h, lb, ub) == "compiled":
        arrays = [np.ascontiguousarray(t.numpy(), np.float64) for t in (H, F, G, h, lb, ub)]
        x, status, relaxed, sigma = active_set.solve_relaxable(*arrays, relax, relax_weight)
        return RelaxableSolution(torch.from_numpy(x).to(H.dtype), torch.from_numpy(status),
                                 torch.from_numpy(relaxed), torch.from_numpy(sigma).to(H.dtype))
    return _solve_relaxable_torch(H, F, G, h, lb, ub, relax, relax_weight, method, bound_rows, hard_solve)


def _solve_relaxable_torch(H, F, G, h, lb, ub, relax, weight, method, bound_rows, hard_solve):
    """The differentiable path of :func:`solve_relaxable`."""
    M = G.shape[1]
    keep = M - bound_rows
    lb_h, ub_h, crossed = fold_bound_rows(lb, ub, G[:, keep:], h[:, keep:])
    # problems with empty folded bounds are solved with the plain bounds, then relaxed below
    lb_h = torch.where(crossed.unsqueeze(-1), lb, lb_h)
    ub_h = torch.where(crossed.unsqueeze(-1), ub, ub_h)
    if hard_solve is None:
        sol = solve_qp(H, F, G[:, :keep], h[:, :keep], lb_h, ub_h, method=method, validate=False)
        x, status = sol.x, sol.status
    else:
        x, status = hard_solve(H, F, G[:, :keep], h[:, :keep], lb_h, ub_h)
    status = torch.where(crossed, torch.full_like(status, QPStatus.INFEASIBLE), status)
    unsolved = status != QPStatus.OPTIMAL
    relaxed = torch.zeros_like(unsolved)
    relaxation = x.new_zeros(x.shape[0])
    if weight > 0 and unsolved.any():
        idx = unsolved.nonzero().squeeze(-1)
        col = -torch.from_numpy(np.asarray(relax, np.bool_)).to(device=G.device, dtype=G.dtype)
        Gr = torch.cat([G[idx], col.expand(idx.numel(), M).unsqueeze(-1)], -1)
        Hr = torch.nn.functional.pad(H[idx], (0, 1, 0, 1))
        Hr[:, -1, -1] = weight
        sol_r = solve_qp(Hr, torch.nn.functional.pad(F[idx], (0, 1)), Gr, h[idx],
                         torch.nn.functional.pad(lb[idx], (0, 1)),
                         torch.nn.functional.pad(ub[idx], (0, 1), value=torch.inf), method=method, validate=False)
        ok = sol_r.status == QPStatus.OPTIMAL
        x = x.index_put((idx,), torch.where(ok.unsqueeze(-1), sol_r.x[:, :-1], x[idx]))
        relaxed = relaxed.index_put((idx,), ok)
        relaxation = relaxation.index_put((idx,), torch.where(ok, sol_r.x[:, -1].detach(),
                                                              torch.zeros_like(ok, dtype=x.dtype)))
    return RelaxableSolution(x, status, relaxed, relaxation)
