"""Tables of ``hmarl bench qp``: ratios to our solver, a ``rich`` table, a Markdown table, strict JSON."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from .competitors import SOLVERS
from .measure import BAD_ERR


def ratios(records: Sequence[dict]) -> list[dict]:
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


def strict_json(obj: Any) -> Any:
    """Replace non-finite floats by ``None`` so the output is strict JSON."""
    if isinstance(obj, dict):
        return {k: strict_json(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [strict_json(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj
