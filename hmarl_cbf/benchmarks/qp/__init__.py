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

import json
import time
from collections.abc import Iterable
from typing import Any

import numpy as np

from ...machine import machine_info
from .competitors import ADAPTERS, SOLVERS, availability
from .measure import CALL_BUDGET_S, REPEAT_BUDGET_S, grad_check, measure, reference_solutions
from .report import markdown_table, print_table, ratios, strict_json
from .workload import dtype_name, make_cbf_workload

MODES: tuple[str, ...] = ("fwd", "fwd_bwd")
DEFAULT_BATCHES: tuple[int, ...] = (64, 1024, 8192)
DEFAULT_NS: tuple[int, ...] = (2, 4)
DEFAULT_MS: tuple[int, ...] = (8, 16)
DEFAULT_DTYPES: tuple[str, ...] = ("float64", "float32")
QUICK_CONFIG: dict[str, tuple[int, ...]] = {"batches": (1024,), "ns": (2,), "ms": (8,)}
#: The competitors' packages, whose versions go with the results.
COMPETITOR_PACKAGES = ("qpth", "cvxpylayers", "proxsuite", "diffcp", "cvxpy", "clarabel")

__all__ = ["ADAPTERS", "SOLVERS", "make_cbf_workload", "markdown_table", "run_method_crossover", "run_qp_benchmark"]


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
    dtypes = [dtype_name(d) for d in (dtypes or DEFAULT_DTYPES)]
    solvers = list(solvers or SOLVERS)
    unknown = set(solvers) - set(SOLVERS)
    if unknown:
        raise ValueError(f"unknown solvers {sorted(unknown)}; choose from {SOLVERS}")
    missing = {s: availability(s) for s in solvers}
    records: list[dict] = []
    grad_checks: dict[tuple[str, int, int], dict] = {}
    per_instance_s: dict[tuple, float] = {}
    for n in ns:
        for m in ms:
            for s in solvers:
                if missing[s] is None and "float64" in dtypes:
                    grad_checks[(s, n, m)] = grad_check(s, n, m, seed)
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
                                rec = measure(s, mode, wl, ref, repeats, per_instance_s)
                            if mode == "fwd_bwd" and dt == "float64" and (s, n, m) in grad_checks:
                                rec["grad_err"] = grad_checks[(s, n, m)]["grad_err"]
                            records.append({**cfg, **rec})
    result = {"machine": machine_info(COMPETITOR_PACKAGES), "records": records, "ratios": ratios(records),
              "grad_checks": list(grad_checks.values()),
              "settings": {"batches": batches, "ns": ns, "ms": ms, "dtypes": dtypes,
                           "solvers": solvers, "repeats": repeats, "seed": seed,
                           "call_budget_s": CALL_BUDGET_S, "repeat_budget_s": REPEAT_BUDGET_S},
              "wall_s": time.perf_counter() - t_start}
    result = strict_json(result)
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
            json.dump({"machine": machine_info(COMPETITOR_PACKAGES), "records": records}, f, indent=1)
    return records
