"""``hmarl report --layout table1``: the paper's Table 1 for our MetaDrive runs.

Rows are scenario × metric, columns the HMARL-CBF variants in the paper's order (on-policy,
on-policy + grouping, off-policy, off-policy + grouping; any other variant of the runs after
them), then one column per rollout JSON policy (``hmarl rollout --json``: the rule-based high
level, uniform skills), then the paper's on-policy number. A run cell is the mean ± std
(population) over the seeds of its ``(env, algo, variant)`` group, a rollout cell its value;
a cell that was not run is "—". Every number is read from the runs' ``eval.json`` and the
rollouts' JSON (METRICS.md names).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .tables import _cell, _fmt, curve_band, group_runs, load_run

#: The scenarios in the paper's order, with its agent counts.
SCENARIOS = {"merging": 15, "intersection": 30, "roundabout": 30, "bottleneck": 25, "tollgate": 40}
#: Table 1's metrics: (METRICS.md name, row label); time and energy are the success-weighted ones.
METRICS = [("success_rate", "success ↑"), ("success_weighted_time", "time ↓"),
           ("success_weighted_energy", "energy ↓"), ("crash_rate", "crash ↓"), ("out_of_road_rate", "out of road ↓"),
           ("safety_rate_exact", "safety rate ↑"), ("qp_infeasible_rate", "QP infeasible ↓")]
#: The paper's HMARL-CBF columns: run label (algo [+ variant]) -> column name.
VARIANT_COLUMNS = {"hmarl-cbf": "HMARL-CBF on-policy", "hmarl-cbf + grouping": "on-policy + grouping",
                   "hmarl-cbf-offpolicy": "off-policy", "hmarl-cbf-offpolicy + grouping": "off-policy + grouping"}
#: Rollout policies -> column name.
POLICY_COLUMNS = {"rules": "rules", "uniform": "uniform skills", "metadrive-idm": "MetaDrive IDM"}
#: The paper's Table 1, HMARL-CBF on-policy (PAPER_RESULTS.md): scenario -> metric -> value.
PAPER_ON_POLICY = {
    "merging": {"success_rate": 0.99, "success_weighted_time": 164.5, "success_weighted_energy": 14.10},
    "intersection": {"success_rate": 0.97, "success_weighted_time": 317.4, "success_weighted_energy": 5.56},
    "roundabout": {"success_rate": 0.99, "success_weighted_time": 403.2, "success_weighted_energy": 9.89},
    "bottleneck": {"success_rate": 0.99, "success_weighted_time": 241.2, "success_weighted_energy": 7.37},
    "tollgate": {"success_rate": 0.99, "success_weighted_time": 369.3, "success_weighted_energy": 8.40},
}
PAPER_COLUMN = "paper (on-policy)"


def load_rollout(path: str | Path) -> dict:
    """A rollout JSON (``hmarl rollout --json``) as ``{"env", "policy", "metrics"}``."""
    data = json.loads(Path(path).read_text())
    cfg = data.get("config", {})
    if "policy" not in cfg or "env" not in cfg:
        raise ValueError(f"{path}: not a rollout JSON (no config.policy / config.env; write one with "
                         "`hmarl rollout --json FILE`)")
    return {"env": cfg["env"], "policy": cfg["policy"], "metrics": data}


def table1(runs: list[dict], rollout_paths: list[str] = ()) -> tuple[list[str], list[list[str]]]:
    """``(header, rows)`` of the Table 1 layout (see the module docstring) for ``runs``
    (:func:`~.tables.load_run`) and rollout JSON files."""
    rollouts = [load_rollout(p) for p in rollout_paths]
    for r in runs + rollouts:
        if not r["env"].startswith("metadrive-"):
            name = r.get("dir", r["env"])
            raise ValueError(f"--layout table1 tabulates the MetaDrive scenarios; {name} is {r['env']}")
    groups = group_runs(runs)
    # the paper's four variants always (a variant not run is a column of "—"), then any other
    run_columns = list(VARIANT_COLUMNS) + sorted({label for _, label in groups} - set(VARIANT_COLUMNS))
    order = list(POLICY_COLUMNS)
    policies = sorted({r["policy"] for r in rollouts}, key=lambda p: (order.index(p) if p in order else len(order), p))
    by_policy = {(r["env"], r["policy"]): r["metrics"] for r in rollouts}
    header = ["env", "agents", "metric", *(VARIANT_COLUMNS.get(lb, lb) for lb in run_columns),
              *(POLICY_COLUMNS.get(p, p) for p in policies), PAPER_COLUMN]
    rows = []
    for scenario, agents in SCENARIOS.items():
        env = f"metadrive-{scenario}"
        for k, (metric, label) in enumerate(METRICS):
            row = [scenario if k == 0 else "", str(agents) if k == 0 else "", label]
            for lb in run_columns:
                group = groups.get((env, lb))
                if group is None:
                    row.append("—")
                    continue
                m, sd = _cell([g["metrics"].get(metric) for g in group])
                row.append("—" if np.isnan(m) else f"{_fmt(m)} ± {_fmt(sd)}")
            for p in policies:
                v = by_policy.get((env, p), {}).get(metric)
                row.append("—" if v is None else _fmt(float(v)))
            paper = PAPER_ON_POLICY[scenario].get(metric)
            row.append("—" if paper is None else f"{paper:g}")
            rows.append(row)
    return header, rows


def markdown(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * 3 + "---:|" * (len(header) - 3)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def latex(header: list[str], rows: list[list[str]]) -> str:
    def tex(cell: str) -> str:
        cell = cell.replace("±", r"$\pm$").replace("↑", r"$\uparrow$").replace("↓", r"$\downarrow$")
        return "--" if cell == "—" else cell.replace("_", r"\_")

    lines = [r"\begin{tabular}{lll" + "c" * (len(header) - 3) + "}", r"\toprule",
             " & ".join(tex(h) for h in header) + r" \\", r"\midrule"]
    lines += [" & ".join(tex(c) for c in r) + r" \\" for r in rows]
    lines += [r"\bottomrule", r"\end{tabular}"]
    return "\n".join(lines) + "\n"


def plot_success_curves(runs: list[dict], path: str | Path) -> None:
    """One panel per scenario: evaluation success against env steps, one line per variant
    (mean over its seeds, ± std band)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = group_runs(runs)
    fig, axes = plt.subplots(1, len(SCENARIOS), figsize=(3.2 * len(SCENARIOS), 3.0), sharey=True)
    for ax, scenario in zip(axes, SCENARIOS, strict=True):
        for (env, label), group in sorted(groups.items()):
            if env != f"metadrive-{scenario}":
                continue
            band = curve_band(group, "eval/success_rate")
            if band is None:
                continue
            x, m, sd, seeds = band
            ax.plot(x, m, label=f"{VARIANT_COLUMNS.get(label, label)} ({seeds})")
            ax.fill_between(x, m - sd, m + sd, alpha=0.25)
        ax.set_title(scenario)
        ax.set_xlabel("env steps")
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=6)
    axes[0].set_ylabel("evaluation success")
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_table1(run_dirs: list[str], rollout_paths: list[str], out_dir: str | Path) -> dict[str, str]:
    """``table1.md``, ``table1.tex`` and ``table1_curves.png`` under ``out_dir``; returns the paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    runs = [load_run(d) for d in run_dirs]
    header, rows = table1(runs, rollout_paths)
    paths = {"markdown": out / "table1.md", "latex": out / "table1.tex", "curves": out / "table1_curves.png"}
    paths["markdown"].write_text(markdown(header, rows))
    paths["latex"].write_text(latex(header, rows))
    plot_success_curves(runs, paths["curves"])
    return {k: str(v) for k, v in paths.items()}
