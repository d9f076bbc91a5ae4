"""Measurements of ``hmarl bench qp``: timed calls, accuracy against the float64 reference
(:func:`hmarl_cbf.qp.reference.solve_reference_rows`: Clarabel plus the exact polish), and
gradients against central finite differences of that reference."""

from __future__ import annotations

import math
import os
import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from ...qp.reference import solve_reference_rows
from .competitors import ADAPTERS, SolverFn
from .workload import make_cbf_workload, stack_box, subset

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
_REF_CACHE: dict[tuple, dict[str, np.ndarray]] = {}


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
        st, x, lam, pol = solve_reference_rows(H[i], F[i], Gf[i], hf[i])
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
        st, x, _, _ = solve_reference_rows(H, Fv, Gf, np.concatenate([hv, ub, -lb]))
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


def measure(solver: str, mode: str, wl: dict, ref: dict, repeats: int,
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
        run_wl = subset(wl, keep)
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
        _, x, status, _ = _call(fn, subset(wl, keep), False)
    except Exception as exc:  # noqa: BLE001
        return {"clean_batch_error": f"{type(exc).__name__}: {exc}"[:300]}
    acc = _accuracy(x, status, subset(wl, keep), sub_ref)
    return {"max_err_clean_batch": acc["max_err"], "n_bad_clean_batch": acc["n_bad"]}


def grad_check(solver: str, n: int, m: int, seed: int) -> dict:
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
    sub = subset(wl, torch.from_numpy(np.isin(np.arange(64), idx)))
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
