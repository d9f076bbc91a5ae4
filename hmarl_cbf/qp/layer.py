"""``solve_qp``: the public batched, differentiable QP solve.

The forward pass finds each problem's optimal active set (on the CPU the compiled dual
active-set method of :mod:`.active_set`; elsewhere exhaustive enumeration for small problems,
interior point + exact polish otherwise) and solves its KKT system in float64; the
backward pass differentiates the KKT conditions of that active set
(OptNet; paper eqs. ``diff``, ``par_deriv``, ``par_deriv_2``). Problems never interact:
each has its own active set, status and gradient.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

import torch

from . import active_set
from .enumeration import (
    DENSE_MAX_PAIRS,
    DENSE_MAX_VARIABLES,
    DENSE_MIN_VARIABLES,
    n_candidates,
    n_structural_candidates,
    row_supports,
    solve_enumeration,
)
from .interior_point import polish, solve_interior_point
from .kkt import kkt_backward
from .planar import inverse, planar_backward, solve_planar
from .problem import (
    QPLayout,
    bound_values,
    column_index,
    compact_rows,
    is_symmetric,
    live_rows,
    padding_free_rows,
    positive_definite,
    prepare,
)
from .status import QPStatus

Method = Literal["auto", "enumerate", "interior_point", "active_set"]

#: ``method="auto"`` enumerates active sets when there are at most this many candidates
#: (measured crossover, see docs/benchmarks.md), else runs the interior-point method.
ENUMERATION_MAX_CANDIDATES = 300

#: The same for two variables (closed-form enumeration, :mod:`.planar`): measured faster than
#: the interior point up to 2 347 candidates (64 rows plus the box; docs/benchmarks.md).
PLANAR_MAX_CANDIDATES = 2400


@dataclass
class QPSolution:
    """Result of :func:`solve_qp` (batch shape ``[...]`` of the inputs).

    Attributes:
        x: ``[..., n]`` solution (differentiable w.r.t. H, F, G, h, lb, ub).
        lam: ``[..., m]`` multipliers of the rows of ``G`` (≥ 0; zero off the active set).
        lam_lb, lam_ub: ``[..., n]`` multipliers of the bounds (zeros if no bound given).
        active: ``[..., m]`` rows of ``G`` in the optimal active set.
        status: ``[...]`` int8 :class:`QPStatus` per problem.
        active_lb, active_ub: ``[..., n]`` bounds in the optimal active set.
    """

    x: torch.Tensor
    lam: torch.Tensor
    lam_lb: torch.Tensor
    lam_ub: torch.Tensor
    active: torch.Tensor
    status: torch.Tensor
    active_lb: torch.Tensor
    active_ub: torch.Tensor

    @property
    def optimal(self) -> torch.Tensor:
        """``[...]`` bool: the problem was solved."""
        return self.status == QPStatus.OPTIMAL


def choose_method(n_rows: int, n: int, method: Method, G: torch.Tensor | None = None) -> str:
    """Resolve ``"auto"``: enumeration for small problems, interior point otherwise
    (crossover measured by ``hmarl bench qp --methods``, see docs/benchmarks.md). With the
    stacked rows ``G`` the structurally singular active sets are not counted, and a batch
    small enough for the one-shot dense enumeration is enumerated whatever its size."""
    if method == "auto":
        count = n_candidates(n_rows, n)
        if n == 2:
            return "enumerate" if count <= PLANAR_MAX_CANDIDATES else "interior_point"
        if count > ENUMERATION_MAX_CANDIDATES and G is not None and count <= 8 * ENUMERATION_MAX_CANDIDATES:
            count = n_structural_candidates(row_supports(G), n)
        if count <= ENUMERATION_MAX_CANDIDATES:
            return "enumerate"
        # a handful of problems (e.g. the few relaxed QPs of one env step): the one-shot dense
        # enumeration is a few dozen tensor operations, the interior point a few hundred
        small = (G is not None and DENSE_MIN_VARIABLES <= n <= DENSE_MAX_VARIABLES
                 and G.shape[0] * count <= DENSE_MAX_PAIRS)
        return "enumerate" if small else "interior_point"
    if method not in ("enumerate", "interior_point"):
        raise ValueError(f"unknown QP method {method!r}; use 'auto', 'enumerate', 'interior_point' or 'active_set'")
    return method


def uses_active_set(method: Method, *tensors) -> bool:
    """Whether :func:`solve_qp` runs the compiled solver (:mod:`.active_set`): asked for, or
    ``"auto"`` with every tensor on the CPU (its forward; with gradients the same implicit
    backward as the other methods)."""
    if method == "active_set":
        return True
    if method != "auto" or not active_set.available():
        return False
    return all(t.device.type == "cpu" for t in tensors if isinstance(t, torch.Tensor))


#: Problems the interior-point method leaves unsettled are enumerated when a problem has at
#: most ``4 × ENUMERATION_MAX_CANDIDATES`` candidates, or while (their number × candidates
#: per problem) stays within this budget.
ENUMERATION_FALLBACK_BUDGET = 50_000


def _interior_point_exact(H, F, G, h, tol: float, max_iter: int):
    """Interior point + polish; problems it does not settle (no verified KKT point and no
    infeasibility certificate: degenerate ones, stragglers) are enumerated when affordable."""
    B, M, n = G.shape
    x_ip, z, s, status = solve_interior_point(H, F, G, h, tol * 0.1, max_iter, leftover=B // 64)
    x, lam, idx, mask, status, verified = polish(H, F, G, h, x_ip, z, s, status, tol)
    # certified infeasible (Farkas) problems are settled; the others go to enumeration
    rest = (~verified & (status != QPStatus.INFEASIBLE)).nonzero().squeeze(-1)
    C = n_candidates(M, n)
    affordable = C <= 4 * ENUMERATION_MAX_CANDIDATES or rest.numel() * C <= ENUMERATION_FALLBACK_BUDGET
    if rest.numel() and affordable:
        idx_r, status_r, x_r, lam_r, ok_r = solve_enumeration(H[rest], F[rest], G[rest], h[rest], tol)
        status_r = torch.where(ok_r | (status_r != QPStatus.OPTIMAL), status_r,
                               torch.full_like(status_r, QPStatus.NUMERICAL))
        x, lam = x.index_put((rest,), x_r), lam.index_put((rest,), lam_r)
        idx, mask = idx.index_put((rest,), idx_r), mask.index_put((rest,), idx_r >= 0)
        status = status.index_put((rest,), status_r)
    return x, lam, idx, mask, status


def _sanitize(H, F, G, h, checked: bool):
    """float64 copies with never-binding rows neutralised and broken problems replaced.

    Returns ``H, F, G, h, broken [B]`` where broken problems (non-finite data, non-PD H)
    are replaced by the trivial problem ``H = I, F = 0, G = 0, h = 1``. ``checked``: the data
    were validated already (finite, PD), so only the ``+inf`` rows need handling.
    """
    H = (H if is_symmetric(H) else 0.5 * (H + H.transpose(1, 2))).double()
    F, G, h = F.double(), G.double(), h.double()
    free_row = h == torch.inf
    if free_row.any():
        G = torch.where(free_row.unsqueeze(-1), torch.zeros_like(G), G)
        h = torch.where(free_row, torch.ones_like(h), h)
    broken = torch.zeros(H.shape[0], dtype=torch.bool, device=H.device)
    if checked:
        return H, F, G, h, broken
    broken = ~(torch.isfinite(H).flatten(1).all(-1) & torch.isfinite(F).all(-1))
    broken |= ~(torch.isfinite(G).flatten(1).all(-1) & torch.isfinite(h).all(-1))
    eye = torch.eye(H.shape[-1], dtype=H.dtype, device=H.device).expand_as(H)
    broken |= ~positive_definite(torch.where(broken[:, None, None], eye, H))
    if broken.any():
        b3, b2 = broken[:, None, None], broken[:, None]
        H = torch.where(b3, eye, H)
        F = torch.where(b2, torch.zeros_like(F), F)
        G = torch.where(b3, torch.zeros_like(G), G)
        h = torch.where(b2, torch.ones_like(h), h)
    return H, F, G, h, broken


class _QPFunction(torch.autograd.Function):
    """Autograd node over a flat batch: ``(H, F, Ḡ, h̄) -> (x, λ, status, active)``."""

    @staticmethod
    def forward(ctx, H, F, G, h, method: str, tol: float, max_iter: int, checked: bool, warm, layout: QPLayout):
        dtype = H.dtype
        H64, F64, G64, h64, broken = _sanitize(H, F, G, h, checked)
        B, M, n = G64.shape
        planar = method in ("enumerate", "active_set") and n == 2
        Hinv = inverse(H64) if planar else H64.new_zeros(0)  # kept for the closed-form backward
        # these return the unconstrained minimiser where unsolved already
        unconstrained_done = planar or method == "active_set"
        if method == "active_set":  # compiled forward (CPU); the same implicit backward
            x, lam, status, idx = active_set.solve_active_set(H64, F64, G64, h64, tol)
            mask = idx >= 0
        elif method == "enumerate":
            if planar and warm is None:
                idx, status, x, lam, ok = solve_planar(H64, F64, G64, h64, tol, Hinv)
            else:
                idx, status, x, lam, ok = solve_enumeration(H64, F64, G64, h64, tol, warm)
            mask = idx >= 0
            if not planar:  # the two-variable solver only returns nonsingular sets
                status = torch.where((status == QPStatus.OPTIMAL) & ~ok, QPStatus.NUMERICAL, status)
        else:
            x, lam, idx, mask, status = _interior_point_exact(H64, F64, G64, h64, tol, max_iter)
        if not checked:
            status = torch.where(broken, QPStatus.NUMERICAL, status)
        optimal = status == QPStatus.OPTIMAL
        if not unconstrained_done and not optimal.all():  # the unsolved: the unconstrained minimiser
            rest = (~optimal).nonzero().squeeze(-1)
            L, _ = torch.linalg.cholesky_ex(H64[rest])
            x = x.index_put((rest,), torch.cholesky_solve(-F64[rest].unsqueeze(-1), L).squeeze(-1))
            lam = lam.index_put((rest,), lam.new_zeros(rest.shape[0], lam.shape[1]))
        x = _clip_unsolved(x, optimal, h, layout)  # (raw h: ±inf kept)
        lam = lam.clamp(min=0.0)
        active = _active_flags(idx, mask, optimal, M)
        ctx.save_for_backward(H64, G64, x, lam, idx, mask, optimal, Hinv)
        ctx.dtype, ctx.planar = dtype, planar
        ctx.mark_non_differentiable(status, active)
        return x.to(dtype), lam.to(dtype), status, active

    @staticmethod
    def backward(ctx, grad_x, grad_lam, grad_status, grad_active):
        H, G, x, lam, idx, mask, optimal, Hinv = ctx.saved_tensors
        if grad_x is None:
            return (None,) * 10
        if ctx.planar:
            gH, gF, gG, gh = planar_backward(Hinv, G, x, lam, idx, grad_x.double(), optimal)
        else:
            gH, gF, gG, gh = kkt_backward(H, G, x, lam, idx, mask, grad_x.double(), optimal)
        dt = ctx.dtype
        return gH.to(dt), gF.to(dt), gG.to(dt), gh.to(dt), None, None, None, None, None, None


def solve_qp(
    H: torch.Tensor,
    F: torch.Tensor,
    G: torch.Tensor | None = None,
    h: torch.Tensor | None = None,
    lb: torch.Tensor | float | None = None,
    ub: torch.Tensor | float | None = None,
    *,
    method: Method = "auto",
    tol: float = 1e-9,
    max_iter: int = 60,
    validate: bool = True,
    presolve: bool = True,
    warm_start: QPSolution | None = None,
) -> QPSolution:
    """Solve a batch of ``min ½ aᵀHa + Fᵀa  s.t.  G a ≤ h,  lb ≤ a ≤ ub``.

    Args:
        H: ``[..., n, n]`` positive-definite cost (its symmetric part is used).
        F: ``[..., n]`` linear cost.
        G: ``[..., m, n]`` inequality rows (``None``: bounds only). h: ``[..., m]``; a ``+inf``
            entry disables its row.
        lb, ub: ``[..., n]`` (or scalar) bounds, ``None`` for unbounded.
        method: ``"auto"``, ``"enumerate"``, ``"interior_point"`` or ``"active_set"``, all exact
            in float64 (see docs/architecture.md). ``"auto"``: on the CPU the compiled dual
            active-set method (:mod:`.active_set`; gradients by the implicit KKT backward),
            elsewhere enumeration for small problems and the interior point for large ones.
        tol: relative feasibility / optimality tolerance of the float64 computation.
        max_iter: interior-point iteration cap.
        validate: raise :class:`~hmarl_cbf.qp.problem.QPInputError` on bad data
            (NaN, ``-inf`` in ``h``, non-PD ``H``). With ``False`` (inside rollouts) such
            problems get status ``NUMERICAL`` and a finite ``x`` instead.
        presolve: (torch methods) drop rows that cannot bind inside the bounds (``h = +inf``, or
            ``h`` above the row's maximum over the box) before choosing the method; exact, it only
            makes the problems smaller (padding slots of CBF rows cost nothing). With two
            variables only the ``h = +inf`` rows are dropped: there a finite row that cannot
            bind costs less in the closed-form enumeration than the test for it.
        warm_start: a previous solution of problems of the same shape (e.g. the last env
            step's): its active sets are tried first and kept where they satisfy the KKT
            conditions (enumeration only; exact, a wrong guess only costs its check).
            The active-set method ignores it (it starts from the unconstrained minimiser).

    Batch dimensions broadcast (a parameter shared by all problems gets the *sum* of the
    per-problem gradients). Inputs may be float32 or float64; the computation runs in
    float64 on the inputs' device and results come back in the input dtype.
    """
    Hb, Fb, Gbar, hbar, layout = prepare(H, F, G, h, lb, ub, validate)
    if Gbar.shape[1] == 0:  # no rows and no bounds: the unconstrained minimiser, by autograd
        return _unflatten(*_solve_unconstrained(Hb, Fb), layout)
    if uses_active_set(method, H, F, G, h, lb, ub):
        if Hb.device.type != "cpu":
            raise ValueError(f"method='active_set' runs on the CPU, got tensors on {Hb.device}; use 'auto'")
        if not needs_grad(Hb, Fb, Gbar, hbar):  # rollouts: no autograd node at all
            return _unflatten(*_solve_compiled_no_grad(Hb, Fb, Gbar, hbar, layout, tol, H.dtype), layout)
        # compiled forward, implicit (KKT) backward
        x, lam, status, active = _QPFunction.apply(Hb, Fb, Gbar, hbar, "active_set", tol, max_iter, validate, None,
                                                   layout)
        return _unflatten(x, lam, status, active, layout)
    args = (method, tol, max_iter, validate)
    live = None
    if presolve and layout.m and Gbar.shape[0]:
        live = live_rows(Gbar, hbar, layout) if layout.n != 2 else padding_free_rows(hbar, layout)
    warm = _warm_rows(warm_start, layout, Gbar.shape[0])
    x, lam, status, active = _solve_compacted(Hb, Fb, Gbar, hbar, live, layout, *args, warm)
    return _unflatten(x, lam, status, active, layout)


def _clip_unsolved(x, optimal, hbar, layout: QPLayout):
    """Unsolved problems' points clipped into their bounds, read back from the last rows of
    ``h̄`` (non-differentiable: they get zero gradients); NaN bounds (broken data) clip nothing."""
    if bool(optimal.all()):
        return x
    n_bounds = len(layout.ub_cols) + len(layout.lb_cols)  # (``h̄`` may hold compacted rows)
    lb, ub = bound_values(hbar.detach().to(x.dtype), replace(layout, m=hbar.shape[1] - n_bounds))
    lb, ub = lb.nan_to_num(nan=-torch.inf), ub.nan_to_num(nan=torch.inf)
    return torch.where(optimal.unsqueeze(-1), x, torch.minimum(torch.maximum(x, lb), ub))


def _active_flags(idx, mask, optimal, M: int):
    """``[B, M]`` bool rows in the optimal active set ``idx`` (``-1``-padded slots point at row 0
    too: accumulated, so they cannot overwrite a real row 0)."""
    hits = torch.zeros(idx.shape[0], M, dtype=torch.int32, device=idx.device)
    if M == 0:  # no rows (an unconstrained problem)
        return hits.bool()
    return hits.scatter_add_(1, idx.clamp(min=0), (mask & optimal.unsqueeze(-1)).to(torch.int32)) > 0


def needs_grad(*tensors) -> bool:
    """Whether autograd records an operation on these tensors (grad mode on, one requires it)."""
    return torch.is_grad_enabled() and any(isinstance(t, torch.Tensor) and t.requires_grad for t in tensors)


def _solve_unconstrained(Hb, Fb):
    """``x = −H⁻¹F`` of problems without any row (differentiable through torch's Cholesky
    solve); a broken ``H`` (not PD, non-finite) gives status ``NUMERICAL`` and ``x = 0``.
    Returns ``x, lam, status, active`` with no rows."""
    Hs = 0.5 * (Hb + Hb.transpose(1, 2))
    L, info = torch.linalg.cholesky_ex(Hs.double())
    ok = (info == 0) & torch.isfinite(Fb).all(-1)
    eye = torch.eye(Hb.shape[-1], dtype=L.dtype, device=L.device)
    L = torch.where(ok[:, None, None], L, eye)
    x = torch.cholesky_solve(-Fb.double().unsqueeze(-1), L).squeeze(-1)
    x = torch.where(ok.unsqueeze(-1), x, torch.zeros_like(x)).to(Hb.dtype)
    status = torch.where(ok, QPStatus.OPTIMAL, QPStatus.NUMERICAL).to(torch.int8)
    B = Hb.shape[0]
    return x, x.new_zeros(B, 0), status, torch.zeros(B, 0, dtype=torch.bool, device=x.device)


def _solve_compiled_no_grad(Hb, Fb, Gbar, hbar, layout: QPLayout, tol: float, dtype):
    """:func:`.active_set.solve_active_set` on the stacked rows without autograd, finished as
    in :class:`_QPFunction` (unsolved points clipped, active flags from the active set).
    Returns ``x, lam, status, active`` over the rows of ``Ḡ``."""
    x, lam, status, idx = active_set.solve_active_set(Hb, Fb, Gbar, hbar, tol)
    optimal = status == QPStatus.OPTIMAL
    x = _clip_unsolved(x, optimal, hbar, layout)
    return x.to(dtype), lam.to(dtype), status, _active_flags(idx, idx >= 0, optimal, Gbar.shape[1])


def _warm_rows(sol: QPSolution | None, layout: QPLayout, B: int) -> torch.Tensor | None:
    """``[B, rows of Ḡ]`` bool active flags of a previous solution of the same shape, or ``None``."""
    if sol is None or tuple(sol.x.shape) != (*layout.batch_shape, layout.n) or sol.active.shape[-1] != layout.m:
        return None
    parts = [sol.active.reshape(B, layout.m)]
    if layout.ub_cols:
        parts.append(sol.active_ub.reshape(B, layout.n)[:, list(layout.ub_cols)])
    if layout.lb_cols:
        parts.append(sol.active_lb.reshape(B, layout.n)[:, list(layout.lb_cols)])
    return torch.cat(parts, 1)


def _warm_index(warm: torch.Tensor | None, n: int) -> torch.Tensor | None:
    """Active flags ``[B, M]`` -> ascending row indices ``[B, n]`` (``-1`` padded; a guess with
    more than ``n`` rows becomes the empty set)."""
    if warm is None:
        return None
    M = warm.shape[1]
    rows = torch.arange(M, device=warm.device).expand_as(warm)
    key = torch.where(warm, rows, rows + M)  # active rows first, in ascending order
    idx = key.sort(1).values[:, :n]
    idx = torch.where(idx < M, idx, torch.full_like(idx, -1))
    too_many = warm.sum(1) > n
    return torch.where(too_many.unsqueeze(-1), torch.full_like(idx, -1), idx)


def _solve_compacted(Hb, Fb, Gbar, hbar, live, layout: QPLayout, method, tol, max_iter, validate, warm=None):
    """One :class:`_QPFunction` call on the problems' live rows; multipliers and active flags
    are mapped back to every row of ``G``. ``warm``: ``[B, rows of Ḡ]`` guessed active flags."""
    compact = compact_rows(Gbar, hbar, layout, live) if live is not None else None
    if compact is None:
        method = choose_method(layout.n_rows, layout.n, method, Gbar)
        return _QPFunction.apply(Hb, Fb, Gbar, hbar, method, tol, max_iter, validate, _warm_index(warm, layout.n),
                                 layout)
    Gc, hc, sel = compact
    method = choose_method(Gc.shape[1], layout.n, method, Gc)
    if warm is not None:  # the guess on the kept rows (a guessed row that was dropped cannot bind)
        kept = torch.gather(warm[:, : layout.m], 1, sel) & torch.isfinite(hc[:, : sel.shape[1]])
        warm = torch.cat([kept, warm[:, layout.m :]], 1)
    x, lam_c, status, active_c = _QPFunction.apply(Hb, Fb, Gc, hc, method, tol, max_iter, validate,
                                                   _warm_index(warm, layout.n), layout)
    m, k = layout.m, sel.shape[1]
    lam = torch.cat([lam_c.new_zeros(lam_c.shape[0], m).scatter(1, sel, lam_c[:, :k]), lam_c[:, k:]], 1)
    active = torch.cat([active_c.new_zeros(active_c.shape[0], m).scatter(1, sel, active_c[:, :k]),
                        active_c[:, k:]], 1)
    return x, lam, status, active


def _bound_part(values, layout: QPLayout, cols: tuple[int, ...], start: int):
    """``[B, n]`` per-variable values of the bound rows ``start : start + len(cols)`` (zero /
    False for variables without a bound row; a view when every variable has one)."""
    n, B = layout.n, values.shape[0]
    part = values[:, start : start + len(cols)]
    if cols == tuple(range(n)):
        return part
    full = values.new_zeros(B, n)
    if cols:
        full[:, column_index(cols)] = part
    return full


def _unflatten(x, lam, status, active, layout: QPLayout) -> QPSolution:
    bs, n, m = layout.batch_shape, layout.n, layout.m
    ub_at, lb_at = m, m + len(layout.ub_cols)
    return QPSolution(
        x=x if x.shape == (*bs, n) else x.reshape(*bs, n),  # no view node when already shaped
        lam=lam[:, :m].reshape(*bs, m),
        lam_lb=_bound_part(lam, layout, layout.lb_cols, lb_at).reshape(*bs, n),
        lam_ub=_bound_part(lam, layout, layout.ub_cols, ub_at).reshape(*bs, n),
        active=active[:, :m].reshape(*bs, m),
        status=status.reshape(bs),
        active_lb=_bound_part(active, layout, layout.lb_cols, lb_at).reshape(*bs, n),
        active_ub=_bound_part(active, layout, layout.ub_cols, ub_at).reshape(*bs, n),
    )
