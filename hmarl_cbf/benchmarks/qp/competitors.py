"""The solvers compared by ``hmarl bench qp``: one adapter each, ``(H, F, G, h, lb, ub) -> (x [B,n],
status [B] or None, captured stdout)``. Every one gets the same mathematical problem; the competitors
get the bounds as extra rows (:func:`~.workload.stack_box`). Imports are lazy: a missing package is
recorded as ``skipped``."""

from __future__ import annotations

import contextlib
import io
import warnings
from collections.abc import Callable
from typing import Any

import torch

from .workload import stack_box

SOLVERS: tuple[str, ...] = ("hmarl", "qpth", "cvxpylayers", "proxsuite")

Tensor = torch.Tensor
SolverFn = Callable[[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor], tuple[Tensor, Any, str]]

_LAYER_CACHE: dict[tuple[int, int], Any] = {}


def _solve_hmarl(H: Tensor, F: Tensor, G: Tensor, h: Tensor, lb: Tensor, ub: Tensor):
    """hmarl_cbf's ``solve_qp`` with native bounds."""
    from hmarl_cbf.qp import solve_qp

    sol = solve_qp(H, F, G, h, lb=lb, ub=ub)
    return sol.x, sol.status, ""


def _solve_qpth(H: Tensor, F: Tensor, G: Tensor, h: Tensor, lb: Tensor, ub: Tensor):
    """qpth's batched PDIPM (default settings) on the rows-form problem."""
    from qpth.qp import QPFunction

    Gf, hf = stack_box(G, h, lb, ub)
    empty = torch.empty(0, dtype=H.dtype)
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        x = QPFunction()(H, F, Gf, hf, empty, empty)
    return x, None, buf.getvalue()


def _cvxpy_layer(n: int, rows: int) -> Any:
    """Cached ``CvxpyLayer`` for ``min ½‖Lᵀa‖² + Fᵀa s.t. G a ≤ h`` with ``rows`` rows."""
    if (n, rows) not in _LAYER_CACHE:
        import cvxpy as cp
        from cvxpylayers.torch import CvxpyLayer

        a = cp.Variable(n)
        L, F = cp.Parameter((n, n)), cp.Parameter(n)
        G, h = cp.Parameter((rows, n)), cp.Parameter(rows)
        prob = cp.Problem(cp.Minimize(0.5 * cp.sum_squares(L.T @ a) + F @ a), [G @ a <= h])
        _LAYER_CACHE[(n, rows)] = CvxpyLayer(prob, parameters=[L, F, G, h], variables=[a])
    return _LAYER_CACHE[(n, rows)]


def _solve_cvxpylayers(H: Tensor, F: Tensor, G: Tensor, h: Tensor, lb: Tensor, ub: Tensor):
    """cvxpylayers (diffcp with Clarabel; ECOS, diffcp's default, is not installed)."""
    Gf, hf = stack_box(G, h, lb, ub)
    layer = _cvxpy_layer(H.shape[-1], Gf.shape[1])
    L = torch.linalg.cholesky(H)
    with warnings.catch_warnings():  # numpy-2 "__array__ ... copy keyword" noise from diffcp
        warnings.simplefilter("ignore", DeprecationWarning)
        (x,) = layer(L, F, Gf, hf, solver_args={"solve_method": "Clarabel"})
    return x.to(H.dtype), None, ""


def _solve_proxsuite(H: Tensor, F: Tensor, G: Tensor, h: Tensor, lb: Tensor, ub: Tensor):
    """proxsuite's torch ``QPFunction`` (default settings) on the rows-form problem."""
    from proxsuite.torch.qplayer import QPFunction

    Gf, hf = stack_box(G, h, lb, ub)
    empty = torch.empty(0, dtype=H.dtype)
    low = torch.full_like(hf, -1e20)
    x, _, _ = QPFunction()(H, F, empty, empty, Gf, low, hf)
    return x, None, ""


ADAPTERS: dict[str, SolverFn] = {
    "hmarl": _solve_hmarl,
    "qpth": _solve_qpth,
    "cvxpylayers": _solve_cvxpylayers,
    "proxsuite": _solve_proxsuite,
}
_PACKAGES = {"hmarl": "hmarl_cbf.qp", "qpth": "qpth.qp", "cvxpylayers": "cvxpylayers.torch",
             "proxsuite": "proxsuite.torch.qplayer"}


def availability(solver: str) -> str | None:
    """``None`` if the solver can be imported, else the reason it cannot."""
    try:
        __import__(_PACKAGES[solver])
        if solver == "hmarl":
            from hmarl_cbf.qp import solve_qp  # noqa: F401
    except Exception as exc:  # noqa: BLE001 - any import failure means "not available"
        return f"not importable: {type(exc).__name__}: {exc}"
    return None
