"""Side-by-side benchmark of batched differentiable QP layers on a CBF-shaped workload.

Solvers compared (every one gets the same mathematical problem
``min ½ aᵀHa + Fᵀa  s.t.  G a ≤ h,  lb ≤ a ≤ ub``):

* ``hmarl``: :func:`hmarl_cbf.qp.solve_qp` (box bounds passed natively).
* ``qpth``: ``qpth.qp.QPFunction`` (batched primal-dual interior point).
* ``cvxpylayers``: ``cvxpylayers.torch.CvxpyLayer`` (diffcp + Clarabel, one cone program per
  instance); ``H`` enters through its Cholesky factor ``L`` as ``½‖Lᵀa‖²`` (the DPP form
  diffcp accepts), the factorisation is part of the timed call and differentiated by torch.
* ``proxsuite``: ``proxsuite.torch.qplayer.QPFunction`` (ProxQP dense, one QP per instance).

The competitors get the bounds as extra rows ``[G; I; -I] a ≤ [h; ub; -lb]``. Competitor
imports are lazy: a missing package is recorded as ``skipped``.

Accuracy is measured against a float64 reference: Clarabel (the solver cvxpy dispatches to,
called directly because cvxpy's per-problem overhead would dominate the run) at tight
tolerances, followed by an exact active-set polish of its solution. Gradients are checked
against central finite differences of that reference.

Entry points: :func:`run_qp_benchmark` and :func:`make_cbf_workload`.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import platform
import statistics
import time
import warnings
from collections.abc import Callable, Iterable, Sequence
from importlib import metadata
from typing import Any

import numpy as np
import torch

SOLVERS: tuple[str, ...] = ("hmarl", "qpth", "cvxpylayers", "proxsuite")
MODES: tuple[str, ...] = ("fwd", "fwd_bwd")
DEFAULT_BATCHES: tuple[int, ...] = (64, 1024, 8192)
DEFAULT_NS: tuple[int, ...] = (2, 4)
DEFAULT_MS: tuple[int, ...] = (8, 16)
DEFAULT_DTYPES: tuple[str, ...] = ("float64", "float32")
QUICK_CONFIG: dict[str, tuple[int, ...]] = {"batches": (1024,), "ns": (2,), "ms": (8,)}

#: A competitor's configuration is skipped when one call is predicted (from the per-instance
#: time measured at a smaller batch of the same configuration) to take longer than this.
CALL_BUDGET_S = 8.0
#: Wall time allowed for the timed repeats of one (configuration, solver, mode); the number of
#: repeats is reduced (down to 1) to fit it.
REPEAT_BUDGET_S = 8.0
#: Per-instance error above which a feasible instance counts as a wrong answer (``n_bad``).
BAD_ERR = 1e-3
#: Number of feasible float64 problems in the gradient check, and the finite-difference step.
GRAD_CHECK_PROBLEMS = 16
FD_STEP = 1e-6

Tensor = torch.Tensor
SolverFn = Callable[[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor], tuple[Tensor, Any, str]]

_REF_CACHE: dict[tuple, dict[str, np.ndarray]] = {}
_LAYER_CACHE: dict[tuple[int, int], Any] = {}


# --------------------------------------------------------------------------------------------
# Workload
# --------------------------------------------------------------------------------------------


def _torch_dtype(dtype: Any) -> torch.dtype:
    """Map ``"float32"``/``"float64"``/``torch.float*`` to a torch dtype."""
    if isinstance(dtype, torch.dtype):
        return dtype
    table = {"float32": torch.float32, "float64": torch.float64}
    if str(dtype) not in table:
        raise ValueError(f"unsupported dtype {dtype!r}; use float32 or float64")
    return table[str(dtype)]


def _dtype_name(dtype: Any) -> str:
    """``"float32"`` or ``"float64"``."""
    return str(_torch_dtype(dtype)).removeprefix("torch.")


def _unit(v: np.ndarray) -> np.ndarray:
    """Normalise the last axis of ``v`` to unit length."""
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def make_cbf_workload(
    batch: int, n: int, m: int, dtype: Any, seed: int, infeasible_share: float = 0.05
) -> dict:
    """Seeded batch of CBF-shaped QPs ``min ½aᵀHa + Fᵀa s.t. G a ≤ h, -1 ≤ a ≤ 1``.

    ``H = s (A Aᵀ + 0.1 I)`` with random scale ``s ∈ [0.5, 2]``; each row of ``G`` is a random
    direction times a random norm in ``[0.2, 5]`` (a quarter of the rows point from a feasible
    reference action ``a_ref ∈ [-0.8, 0.8]ⁿ`` towards the unconstrained optimum, so constraints
    are active); ``h = G a_ref + margin``. A share of instances is made infeasible by replacing
    rows 0 and 1 by ``g`` and ``-g`` with right-hand sides summing to a negative number.
    The data are rounded to float32 for both dtypes, so the float32 and float64 workloads of a
    seed are the same mathematical problems.

    Returns a dict with ``H [B,n,n]``, ``F [B,n]``, ``G [B,m,n]``, ``h [B,m]``, ``lb [n]``,
    ``ub [n]``, ``w [B,n]`` (loss weights) as tensors of ``dtype``, ``infeasible [B]`` (bool
    tensor), and the metadata ``batch, n, m, dtype, seed, infeasible_share``.
    """
    if m < 2:
        raise ValueError("m must be at least 2 (infeasible instances use two opposing rows)")
    rng = np.random.default_rng([seed, batch, n, m])
    A = rng.standard_normal((batch, n, n)) / math.sqrt(n)
    scale = np.exp(rng.uniform(math.log(0.5), math.log(2.0), (batch, 1, 1)))
    H = scale * (A @ A.transpose(0, 2, 1) + 0.1 * np.eye(n))
    F = rng.normal(0.0, 2.0, (batch, n))
    a_ref = rng.uniform(-0.8, 0.8, (batch, n))
    a_unc = -np.linalg.solve(H, F[..., None])[..., 0]
    dirs = _unit(rng.standard_normal((batch, m, n)))
    k = max(1, m // 4)
    toward = _unit(a_unc - a_ref)[:, None, :] + 0.3 * rng.standard_normal((batch, k, n))
    dirs[:, :k] = _unit(toward)
    norms = np.exp(rng.uniform(math.log(0.2), math.log(5.0), (batch, m)))
    G = dirs * norms[..., None]
    h = np.einsum("bmn,bn->bm", G, a_ref) + rng.uniform(0.05, 0.5, (batch, m)) * norms
    infeasible = np.zeros(batch, dtype=bool)
    n_inf = int(round(infeasible_share * batch))
    if infeasible_share > 0 and batch > 1:
        n_inf = max(1, n_inf)
    if n_inf:
        idx = rng.choice(batch, size=min(n_inf, batch), replace=False)
        infeasible[idx] = True
        G[idx, 1] = -G[idx, 0]
        c = np.einsum("bn,bn->b", G[idx, 0], a_ref[idx])
        gap = rng.uniform(0.05, 0.5, idx.size) * norms[idx, 0]
        h[idx, 0] = c - gap
        h[idx, 1] = -c - gap
    w = rng.standard_normal((batch, n))
    td = _torch_dtype(dtype)

    def cast(a: np.ndarray) -> Tensor:
        return torch.from_numpy(a.astype(np.float32).astype(np.float64)).to(td)

    return {
        "H": cast(H), "F": cast(F), "G": cast(G), "h": cast(h),
        "lb": cast(-np.ones(n)), "ub": cast(np.ones(n)), "w": cast(w),
        "infeasible": torch.from_numpy(infeasible),
        "batch": batch, "n": n, "m": m, "dtype": _dtype_name(dtype), "seed": seed,
        "infeasible_share": infeasible_share,
    }


def _subset(wl: dict, keep: Tensor) -> dict:
    """Workload restricted to the instances where ``keep [B]`` is true."""
    out = dict(wl)
    for key in ("H", "F", "G", "h", "w", "infeasible"):
        out[key] = wl[key][keep]
    out["batch"] = int(keep.sum())
    return out


def stack_box(G: Tensor, h: Tensor, lb: Tensor, ub: Tensor) -> tuple[Tensor, Tensor]:
    """Bounds as rows: ``G [B,m,n], h [B,m], lb/ub [n] or [B,n]`` → ``[B,m+2n,n], [B,m+2n]``."""
    B, _, n = G.shape
    eye = torch.eye(n, dtype=G.dtype).expand(B, n, n)
    Gf = torch.cat([G, eye, -eye], dim=1)
    hf = torch.cat([h, ub.expand(B, n).to(h.dtype), -lb.expand(B, n).to(h.dtype)], dim=1)
    return Gf, hf


# --------------------------------------------------------------------------------------------
# Float64 reference (Clarabel + exact active-set polish)
# --------------------------------------------------------------------------------------------


def _polish(
    H: np.ndarray, F: np.ndarray, Gf: np.ndarray, hf: np.ndarray, x: np.ndarray, z: np.ndarray
) -> tuple[np.ndarray, np.ndarray, bool]:
    """Solve the KKT system of the active set ``{z > slack}``; returns ``x, lam, polished``.

    Shapes: ``H [n,n], F [n], Gf [M,n], hf [M], x [n], z [M]``. Falls back to the inputs when
    the polished point is not primal/dual feasible or moved more than 1e-6.
    """
    n = H.shape[0]
    act = z > hf - Gf @ x
    k = int(act.sum())
    if k > n:
        return x, z, False
    Ga = Gf[act]
    K = np.zeros((n + k, n + k))
    K[:n, :n] = H
    K[:n, n:] = Ga.T
    K[n:, :n] = Ga
    try:
        sol = np.linalg.solve(K, np.concatenate([-F, hf[act]]))
    except np.linalg.LinAlgError:
        return x, z, False
    xp, lam_a = sol[:n], sol[n:]
    tol = 1e-9 * (1.0 + np.abs(hf).max())
    ok = (lam_a.min(initial=0.0) >= -1e-9 and (Gf @ xp - hf).max() <= tol
          and np.abs(xp - x).max() <= 1e-6)
    if not ok:
        return x, z, False
    lam = np.zeros_like(z)
    lam[act] = lam_a
    return xp, lam, True


def _reference_one(
    H: np.ndarray, F: np.ndarray, Gf: np.ndarray, hf: np.ndarray
) -> tuple[int, np.ndarray, np.ndarray, bool]:
    """Solve one QP (rows-form bounds) in float64; returns ``status, x [n], lam [M], polished``.

    ``status`` is 0 solved, 1 primal infeasible, 2 anything else (x, lam are NaN unless 0).
    """
    import clarabel
    import scipy.sparse as sp

    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = settings.tol_gap_rel = 1e-12
    settings.tol_feas = 1e-12
    settings.tol_ktratio = 1e-10
    settings.max_iter = 400
    cones = [clarabel.NonnegativeConeT(Gf.shape[0])]
    solver = clarabel.DefaultSolver(sp.csc_matrix(np.triu(H)), F, sp.csc_matrix(Gf), hf, cones,
                                    settings)
    res = solver.solve()
    status = str(res.status)
    n, M = H.shape[0], Gf.shape[0]
    if status not in ("Solved", "AlmostSolved"):
        code = 1 if "PrimalInfeasible" in status else 2
        return code, np.full(n, np.nan), np.full(M, np.nan), False
    x, lam, polished = _polish(H, F, Gf, hf, np.asarray(res.x), np.asarray(res.z))
    return 0, x, lam, polished


def reference_solutions(wl: dict) -> dict[str, np.ndarray]:
    """Float64 reference of a workload (cached per workload; float32 and float64 share it).

    Returns ``status [B]`` (0 solved, 1 infeasible, 2 other), ``x [B,n]``, ``lam [B,m+2n]``,
    ``polished [B]`` and ``margin [B]`` (min over rows of ``max(lam, slack)``: strict
    complementarity, which makes finite differences valid).
    """
    key = (wl["batch"], wl["n"], wl["m"], wl["seed"], wl["infeasible_share"])
    if key in _REF_CACHE:
        return _REF_CACHE[key]
    Gf, hf = stack_box(wl["G"], wl["h"], wl["lb"], wl["ub"])
    H, F = wl["H"].double().numpy(), wl["F"].double().numpy()
    Gf, hf = Gf.double().numpy(), hf.double().numpy()
    B, n = F.shape
    out = {"status": np.zeros(B, np.int64), "x": np.zeros((B, n)),
           "lam": np.zeros(hf.shape), "polished": np.zeros(B, bool), "margin": np.zeros(B)}
    for i in range(B):
        st, x, lam, pol = _reference_one(H[i], F[i], Gf[i], hf[i])
        out["status"][i], out["x"][i], out["lam"][i], out["polished"][i] = st, x, lam, pol
        out["margin"][i] = np.maximum(lam, hf[i] - Gf[i] @ x).min() if st == 0 else 0.0
    _REF_CACHE[key] = out
    return out


def _fd_gradients(
    H: np.ndarray, F: np.ndarray, G: np.ndarray, h: np.ndarray, lb: np.ndarray, ub: np.ndarray,
    w: np.ndarray, step: float = FD_STEP,
) -> tuple[np.ndarray, np.ndarray]:
    """Central differences of ``L = w·x*`` for one problem: returns ``dL/dh [m], dL/dF [n]``."""
    n = H.shape[0]
    eye = np.eye(n)
    Gf = np.concatenate([G, eye, -eye])

    def loss(Fv: np.ndarray, hv: np.ndarray) -> float:
        st, x, _, _ = _reference_one(H, Fv, Gf, np.concatenate([hv, ub, -lb]))
        return float(w @ x) if st == 0 else math.nan

    def central(base: np.ndarray, f: Callable[[np.ndarray], float]) -> np.ndarray:
        g = np.zeros_like(base)
        for j in range(base.size):
            e = np.zeros_like(base)
            e[j] = step
            g[j] = (f(base + e) - f(base - e)) / (2 * step)
        return g

    dh = central(h, lambda hv: loss(F, hv))
    dF = central(F, lambda Fv: loss(Fv, h))
    return dh, dF


# --------------------------------------------------------------------------------------------
# Solver adapters: (H, F, G, h, lb, ub) -> (x [B,n], status [B] or None, captured stdout)
# --------------------------------------------------------------------------------------------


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


def _availability(solver: str) -> str | None:
    """``None`` if the solver can be imported, else the reason it cannot."""
    try:
        __import__(_PACKAGES[solver])
        if solver == "hmarl":
            from hmarl_cbf.qp import solve_qp  # noqa: F401
    except Exception as exc:  # noqa: BLE001 - any import failure means "not available"
        return f"not importable: {type(exc).__name__}: {exc}"
    return None


# --------------------------------------------------------------------------------------------
# Measurements
# --------------------------------------------------------------------------------------------


def _call(fn: SolverFn, wl: dict, backward: bool) -> tuple[float, Tensor, Any, str]:
    """One timed call (forward, plus ``sum(x*w)`` backward to H, F, G, h if ``backward``).

    Returns ``seconds, x [B,n] (detached), status [B] or None, captured stdout``.
    """
    leaves = [wl[k].detach().clone().requires_grad_(backward) for k in ("H", "F", "G", "h")]
    t0 = time.perf_counter()
    x, status, out = fn(*leaves, wl["lb"], wl["ub"])
    if backward:
        (x * wl["w"]).sum().backward()
    elapsed = time.perf_counter() - t0
    return elapsed, x.detach(), status, out


def _accuracy(x: Tensor, status: Any, wl: dict, ref: dict[str, np.ndarray]) -> dict:
    """Error vs the reference on feasible instances and the infeasible-instance outcomes."""
    xs = x.double().numpy()
    inf_mask = wl["infeasible"].numpy()
    feas = (~inf_mask) & (ref["status"] == 0)
    finite = np.isfinite(xs).all(axis=1)
    err = np.abs(xs - ref["x"]).max(axis=1)
    fe = err[feas]
    rec: dict[str, Any] = {
        "n_feasible": int(feas.sum()),
        "nan_feasible": int((~finite[feas]).sum()),
        "max_err": float(fe.max()) if fe.size and finite[feas].all() else None,
        "median_err": float(np.median(fe[np.isfinite(fe)])) if np.isfinite(fe).any() else None,
        "n_bad": int((~(fe <= BAD_ERR)).sum()),
        "n_infeasible": int(inf_mask.sum()),
        "ref_infeasible": int((ref["status"][inf_mask] == 1).sum()),
        "nan_count": int((~finite[inf_mask]).sum()),
        "status_api": status is not None,
        "infeasible_detected": None,
        "infeasible_flagged": None,
        "feasible_not_optimal": None,
    }
    if status is not None:
        st = torch.as_tensor(status).numpy()
        rec["infeasible_detected"] = int((st[inf_mask] == 1).sum())
        rec["infeasible_flagged"] = int((st[inf_mask] != 0).sum())
        rec["feasible_not_optimal"] = int((st[feas] != 0).sum())
    return rec


def _measure(solver: str, mode: str, wl: dict, ref: dict, repeats: int,
             per_instance_s: dict) -> dict:
    """Time one (workload, solver, mode); never raises. Fills ``per_instance_s`` for budgets."""
    rec: dict[str, Any] = {"solver": solver, "mode": mode, "median_ms": None, "max_err": None,
                           "raised": False, "error": None, "feasible_only": False,
                           "skipped": None}
    key = (solver, mode, wl["n"], wl["m"], wl["dtype"])
    rec["load1"] = os.getloadavg()[0]  # a busy machine (other processes) skews the timings
    if key in per_instance_s and solver != "hmarl":  # hmarl is the baseline: never skipped
        predicted = per_instance_s[key] * wl["batch"]
        if predicted > CALL_BUDGET_S:
            rec["skipped"] = (f"one call predicted to take {predicted:.0f} s "
                              f"(> {CALL_BUDGET_S:.0f} s budget)")
            return rec
    fn, backward = ADAPTERS[solver], mode == "fwd_bwd"
    run_wl, run_ref = wl, ref
    try:
        t, x, status, out = _call(fn, wl, backward)
    except Exception as exc:  # noqa: BLE001 - a competitor failing is a result
        rec["raised"], rec["error"] = True, f"{type(exc).__name__}: {exc}"[:500]
        keep = ~wl["infeasible"]
        run_wl = _subset(wl, keep)
        run_ref = {k: v[keep.numpy()] for k, v in ref.items()}
        rec["feasible_only"] = True
        try:
            t, x, status, out = _call(fn, run_wl, backward)
        except Exception as exc2:  # noqa: BLE001
            rec["error"] += f" | feasible-only: {type(exc2).__name__}: {exc2}"[:500]
            return rec
    rec.update(_accuracy(x, status, run_wl, run_ref))
    if rec["feasible_only"]:
        rec["n_infeasible"] = int(wl["infeasible"].sum())
    rec["stdout_warnings"] = out.count("\n") if out else 0
    n_rep = max(1, min(repeats, int(REPEAT_BUDGET_S / max(t, 1e-9))))
    times = [_call(fn, run_wl, backward)[0] for _ in range(n_rep)]
    rec["median_ms"] = 1e3 * statistics.median(times)
    rec["min_ms"] = 1e3 * min(times)
    rec["repeats"] = n_rep
    # min, not median: the prediction should not be inflated by a busy machine
    per_instance_s[key] = min(times) / max(run_wl["batch"], 1)
    if mode == "fwd" and rec["n_bad"] and not rec["feasible_only"] and rec["n_infeasible"]:
        rec.update(_clean_batch_accuracy(fn, wl, ref))
    return rec


def _clean_batch_accuracy(fn: SolverFn, wl: dict, ref: dict) -> dict:
    """Error on a batch without the infeasible instances (do they spoil the others?)."""
    keep = ~wl["infeasible"]
    sub_ref = {k: v[keep.numpy()] for k, v in ref.items()}
    try:
        _, x, status, _ = _call(fn, _subset(wl, keep), False)
    except Exception as exc:  # noqa: BLE001
        return {"clean_batch_error": f"{type(exc).__name__}: {exc}"[:300]}
    acc = _accuracy(x, status, _subset(wl, keep), sub_ref)
    return {"max_err_clean_batch": acc["max_err"], "n_bad_clean_batch": acc["n_bad"]}


def _grad_check(solver: str, n: int, m: int, seed: int) -> dict:
    """dL/dh and dL/dF of ``solver`` vs central finite differences of the reference.

    Uses the first :data:`GRAD_CHECK_PROBLEMS` feasible, polished, strictly complementary
    problems of the float64 B=64 workload. ``grad_err`` is the max over problems of
    ``‖g - g_fd‖∞ / max(‖g_fd‖∞, 1e-6)`` with ``g = [dL/dh, dL/dF]``.
    """
    wl = make_cbf_workload(64, n, m, "float64", seed)
    ref = reference_solutions(wl)
    ok = (~wl["infeasible"].numpy()) & (ref["status"] == 0) & ref["polished"]
    ok &= ref["margin"] > 1e-3
    idx = np.flatnonzero(ok)[:GRAD_CHECK_PROBLEMS]
    sub = _subset(wl, torch.from_numpy(np.isin(np.arange(64), idx)))
    key = ("fd", n, m, seed)
    if key not in _REF_CACHE:
        fd = [_fd_gradients(*(sub[k][i].numpy() for k in ("H", "F", "G", "h")),
                            sub["lb"].numpy(), sub["ub"].numpy(), sub["w"][i].numpy())
              for i in range(sub["batch"])]
        _REF_CACHE[key] = {"dh": np.stack([d[0] for d in fd]), "dF": np.stack([d[1] for d in fd])}
    fd = _REF_CACHE[key]
    out: dict[str, Any] = {"solver": solver, "n": n, "m": m, "problems": int(sub["batch"]),
                           "grad_err": None, "error": None}
    try:
        F = sub["F"].clone().requires_grad_(True)
        h = sub["h"].clone().requires_grad_(True)
        x, _, _ = ADAPTERS[solver](sub["H"], F, sub["G"], h, sub["lb"], sub["ub"])
        (x * sub["w"]).sum().backward()
    except Exception as exc:  # noqa: BLE001
        out["error"] = f"{type(exc).__name__}: {exc}"[:500]
        return out
    g = np.concatenate([h.grad.double().numpy(), F.grad.double().numpy()], axis=1)
    g_fd = np.concatenate([fd["dh"], fd["dF"]], axis=1)
    diff = np.abs(g - g_fd).max(axis=1)
    scale = np.maximum(np.abs(g_fd).max(axis=1), 1e-6)
    out["grad_err"] = float(np.max(diff / scale)) if np.isfinite(diff).all() else None
    out["grad_abs_err"] = float(np.max(diff)) if np.isfinite(diff).all() else None
    return out


# --------------------------------------------------------------------------------------------
# Reporting
# --------------------------------------------------------------------------------------------


def _version(dist: str) -> str | None:
    """Installed version of a distribution, or ``None``."""
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def machine_info() -> dict:
    """Platform, CPU count, thread count and package versions."""
    info = {"platform": platform.platform(), "processor": platform.processor(),
            "python": platform.python_version(), "cpu_count": os.cpu_count(),
            "torch_threads": torch.get_num_threads()}
    for dist in ("torch", "numpy", "qpth", "cvxpylayers", "proxsuite", "diffcp", "cvxpy",
                 "clarabel", "hmarl-cbf"):
        info[dist] = _version(dist)
    return info


def _ratios(records: Sequence[dict]) -> list[dict]:
    """``median_ms(competitor) / median_ms(hmarl)`` for each config and mode."""
    cfg = ("batch", "n", "m", "dtype", "mode")
    base = {tuple(r[k] for k in cfg): r["median_ms"] for r in records
            if r["solver"] == "hmarl" and r["median_ms"]}
    out = []
    for r in records:
        b = base.get(tuple(r[k] for k in cfg))
        if r["solver"] != "hmarl" and b and r["median_ms"]:
            out.append({**{k: r[k] for k in cfg}, "solver": r["solver"],
                        "ratio": r["median_ms"] / b, "feasible_only": r["feasible_only"]})
    return out


def _fmt(v: Any, spec: str = ".2e") -> str:
    """Table cell for a number or ``None``."""
    return "-" if v is None else format(v, spec)


def print_table(result: dict) -> None:
    """Print the records as a ``rich`` table."""
    from rich.console import Console
    from rich.table import Table

    ratio = {(r["batch"], r["n"], r["m"], r["dtype"], r["mode"], r["solver"]): r["ratio"]
             for r in result["ratios"]}
    table = Table(title="Batched differentiable QP layers (CBF workload)")
    for col in ("B", "n", "m", "dtype", "mode", "solver", "median ms", "x/hmarl", "max_err",
                "grad_err", "infeas det/flag/nan", "note"):
        table.add_column(col, justify="left" if col in ("solver", "note") else "right")
    for r in result["records"]:
        rk = (r["batch"], r["n"], r["m"], r["dtype"], r["mode"], r["solver"])
        if r.get("n_infeasible") is None:
            inf = "-"
        else:
            det = "?" if r.get("infeasible_detected") is None else r["infeasible_detected"]
            flag = "?" if r.get("infeasible_flagged") is None else r["infeasible_flagged"]
            inf = f"{det}/{flag}/{r.get('nan_count', '-')} of {r['n_infeasible']}"
        note = r["skipped"] or ""
        if r.get("error"):
            note = ("feasible-only; " if r["feasible_only"] else "") + "raised: " + r["error"][:60]
        if r.get("nan_feasible"):
            note += f" NaN on {r['nan_feasible']} feasible"
        if r.get("n_bad"):
            note += f" {r['n_bad']}/{r['n_feasible']} wrong (>{BAD_ERR:g})"
            if r.get("n_bad_clean_batch") is not None:
                note += f"; {r['n_bad_clean_batch']} w/o infeasible in batch"
        table.add_row(str(r["batch"]), str(r["n"]), str(r["m"]), r["dtype"], r["mode"],
                      r["solver"], _fmt(r["median_ms"], ".1f"), _fmt(ratio.get(rk), ".1f"),
                      _fmt(r.get("max_err")), _fmt(r.get("grad_err")), inf, note.strip())
    Console(width=200).print(table)


def markdown_table(result: dict, mode: str = "fwd_bwd") -> str:
    """One Markdown row per configuration: each solver's median ms, its ratio to hmarl
    (``x/hmarl``: how many times slower) and its max solution error."""
    by_cfg: dict[tuple, dict[str, dict]] = {}
    for r in result["records"]:
        if r["mode"] == mode:
            by_cfg.setdefault((r["batch"], r["n"], r["m"], r["dtype"]), {})[r["solver"]] = r
    solvers = [s for s in SOLVERS if any(s in v for v in by_cfg.values())]
    head = "| B | n | m | dtype | " + " | ".join(f"{s} ms (x/hmarl, max err)" for s in solvers) + " |"
    lines = [head, "|" + "---|" * (4 + len(solvers))]
    for (b, n, m, dt), recs in sorted(by_cfg.items()):
        base = recs.get("hmarl", {}).get("median_ms")
        cells = []
        for s in solvers:
            r = recs.get(s)
            if r is None or r.get("median_ms") is None:
                cells.append("skipped" if r else "-")
                continue
            ratio = f"{r['median_ms'] / base:.1f}x, " if base and s != "hmarl" else ""
            cells.append(f"{r['median_ms']:.1f} ({ratio}{_fmt(r.get('max_err'))})")
        lines.append(f"| {b} | {n} | {m} | {dt} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _clean(obj: Any) -> Any:
    """Replace non-finite floats by ``None`` so the output is strict JSON."""
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


# --------------------------------------------------------------------------------------------
# Entry point
# --------------------------------------------------------------------------------------------


def run_qp_benchmark(
    json_path: str | None = None,
    quick: bool = False,
    batches: Iterable[int] | None = None,
    ns: Iterable[int] | None = None,
    ms: Iterable[int] | None = None,
    dtypes: Iterable[Any] | None = None,
    solvers: Iterable[str] | None = None,
    repeats: int = 5,
    seed: int = 0,
) -> dict:
    """Run the benchmark, print a table, optionally write JSON, and return the result.

    ``quick=True`` defaults to B=1024, n=2, m=8 (explicit arguments still win). Returns
    ``{"machine": {...}, "records": [...], "ratios": [...], "grad_checks": [...]}``; each
    record has ``batch, n, m, dtype, solver, mode, median_ms, max_err`` plus accuracy,
    infeasibility (``n_infeasible, infeasible_detected, nan_count, raised, error,
    feasible_only``) and budget (``skipped, repeats``) fields; float64 ``fwd_bwd`` records
    also carry ``grad_err``.
    """
    t_start = time.perf_counter()
    defaults = QUICK_CONFIG if quick else {"batches": DEFAULT_BATCHES, "ns": DEFAULT_NS,
                                           "ms": DEFAULT_MS}
    batches = sorted(batches or defaults["batches"])
    ns, ms = list(ns or defaults["ns"]), list(ms or defaults["ms"])
    dtypes = [_dtype_name(d) for d in (dtypes or DEFAULT_DTYPES)]
    solvers = list(solvers or SOLVERS)
    unknown = set(solvers) - set(SOLVERS)
    if unknown:
        raise ValueError(f"unknown solvers {sorted(unknown)}; choose from {SOLVERS}")
    missing = {s: _availability(s) for s in solvers}
    records: list[dict] = []
    grad_checks: dict[tuple[str, int, int], dict] = {}
    per_instance_s: dict[tuple, float] = {}
    for n in ns:
        for m in ms:
            for s in solvers:
                if missing[s] is None and "float64" in dtypes:
                    grad_checks[(s, n, m)] = _grad_check(s, n, m, seed)
            for batch in batches:
                for dt in dtypes:
                    wl = make_cbf_workload(batch, n, m, dt, seed)
                    ref = reference_solutions(wl)
                    for s in solvers:
                        for mode in MODES:
                            cfg = {"batch": batch, "n": n, "m": m, "dtype": dt}
                            if missing[s] is not None:
                                rec = {"solver": s, "mode": mode, "median_ms": None,
                                       "max_err": None, "skipped": missing[s],
                                       "feasible_only": False}
                            else:
                                rec = _measure(s, mode, wl, ref, repeats, per_instance_s)
                            if mode == "fwd_bwd" and dt == "float64" and (s, n, m) in grad_checks:
                                rec["grad_err"] = grad_checks[(s, n, m)]["grad_err"]
                            records.append({**cfg, **rec})
    result = {"machine": machine_info(), "records": records, "ratios": _ratios(records),
              "grad_checks": list(grad_checks.values()),
              "settings": {"batches": batches, "ns": ns, "ms": ms, "dtypes": dtypes,
                           "solvers": solvers, "repeats": repeats, "seed": seed,
                           "call_budget_s": CALL_BUDGET_S, "repeat_budget_s": REPEAT_BUDGET_S},
              "wall_s": time.perf_counter() - t_start}
    result = _clean(result)
    print_table(result)
    if json_path:
        with open(json_path, "w") as f:
            json.dump(result, f, indent=1)
    return result


def run_method_crossover(json_path: str | None = None, batch: int = 1024, repeats: int = 5,
                         seed: int = 0) -> list[dict]:
    """Forward + backward median ms of each ``solve_qp`` method on the CBF workload, per
    ``(n, m)``: the measurements behind ``method="auto"`` (the compiled active-set method on
    the CPU; enumeration or the interior point elsewhere). Returns (and writes) records
    ``{"batch", "n", "m", "method", "candidates", "median_ms"}``."""
    from ..qp import solve_qp
    from ..qp.enumeration import n_candidates

    configs = [(2, 8), (2, 16), (2, 64), (3, 8), (4, 8)]
    records = []
    for n, m in configs:
        wl = make_cbf_workload(batch, n, m, "float64", seed)
        cand = n_candidates(m + 2 * n, n)
        for method in ("active_set", "enumerate", "interior_point"):
            times = []
            for _ in range(repeats + 1):
                H, F, G, h = (wl[k].clone().requires_grad_(True) for k in ("H", "F", "G", "h"))
                t0 = time.perf_counter()
                sol = solve_qp(H, F, G, h, wl["lb"], wl["ub"], method=method)
                (sol.x * wl["w"]).sum().backward()
                times.append(time.perf_counter() - t0)
            records.append({"batch": batch, "n": n, "m": m, "method": method, "candidates": cand,
                            "median_ms": 1000 * float(np.median(times[1:]))})
            print(records[-1])
    if json_path:
        with open(json_path, "w") as f:
            json.dump({"machine": machine_info(), "records": records}, f, indent=1)
    return records
