"""``hmarl report``: paper-format tables (mean ± std over seeds) and learning-curve plots.

Runs are grouped by ``(env, algo, variant)`` (the seeds of one configuration; the variant names
what distinguishes runs of one algorithm, :func:`run_variant`); every number comes from the
runs' own ``eval.json`` and ``progress.csv`` (METRICS.md names).
"""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import numpy as np

from ..config import GroupingConfig

LIDAR_COLUMNS = ["success_rate", "safety_rate", "safety_rate_exact", "reward", "min_barrier", "qp_infeasible_rate",
                 "steps_to_final_success"]
#: Driving-suite runs: METRICS.md's driving metrics (the paper's Table 1 "Time" / "Energy" are
#: the success-weighted ones).
DRIVING_RUN_COLUMNS = ["success_rate", "crash_rate", "out_of_road_rate", "success_weighted_time",
                       "success_weighted_energy", "safety_rate_exact", "reward", "qp_infeasible_rate",
                       "steps_to_final_success"]
#: A run reached its final success rate at the first evaluation within this fraction of it.
FINAL_SUCCESS_FRACTION = 0.95


def steps_to_final_success(curve: list[dict]) -> int | None:
    """Env steps of the first periodic evaluation whose success rate is at least
    ``FINAL_SUCCESS_FRACTION`` of the last one (sample efficiency); ``None`` without evaluations
    or when the final success rate is 0."""
    pts = [(int(float(r["env_steps"])), float(r["eval/success_rate"])) for r in curve
           if r.get("eval/success_rate") not in (None, "")]
    if not pts or pts[-1][1] <= 0.0:
        return None
    return next(step for step, v in pts if v >= FINAL_SUCCESS_FRACTION * pts[-1][1])


def run_variant(cfg: dict) -> str:
    """What distinguishes a run from other runs of its algorithm, from its config: ``"grouping"``
    (``grouping.enabled``; with its ``group_size`` where that is not the default), and any
    setting of :data:`VARIANT_KEYS` off its default, joined by ``" + "``; ``""`` for the
    algorithm as it comes."""
    grouping, parts = cfg.get("grouping", {}), []
    if grouping.get("enabled"):
        size = grouping.get("group_size", GroupingConfig.group_size)
        parts.append("grouping" if size == GroupingConfig.group_size else f"grouping(group_size={size})")
    for key, default in VARIANT_KEYS.items():
        value = cfg.get(key, default)
        if value != default:
            parts.append(f"{key}={value}")
    return " + ".join(parts)


#: Top-level config keys that make a variant when off their default (their default here).
VARIANT_KEYS = {"low_level_gradient": "score", "low_level": "cbf-qp", "constraint_dropout": 0.0, "init_low_level": "",
                "freeze_low_level": False}


def load_run(run_dir: str | Path) -> dict:
    run_dir = Path(run_dir)
    path = run_dir / "eval.json"
    if not path.exists():
        raise FileNotFoundError(f"{run_dir} has no eval.json (is the run finished? `hmarl eval {run_dir}` writes one "
                                "with --json)")
    data = json.loads(path.read_text())
    curve = []
    if (run_dir / "progress.csv").exists():
        with (run_dir / "progress.csv").open() as f:
            curve = list(csv.DictReader(f))
    cfg = data.get("run", {}).get("config", {})
    variant = run_variant(cfg)
    data = {**data, "steps_to_final_success": steps_to_final_success(curve)}
    return {"dir": str(run_dir), "env": cfg.get("env", data["config"]["env"]), "algo": cfg.get("algo", "?"),
            "variant": variant, "label": cfg.get("algo", "?") + (f" + {variant}" if variant else ""),
            "seed": cfg.get("seed"), "metrics": data, "curve": curve}


def group_runs(runs: list[dict]) -> dict[tuple[str, str], list[dict]]:
    """Runs by ``(env, label)``: the label is the algorithm and its variant (one per
    ``(env, algo, variant)``)."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in runs:
        groups.setdefault((r["env"], r["label"]), []).append(r)
    return groups


def _num(v) -> float:
    return float("nan") if v is None else float(v)


def _cell(values: list[float]) -> tuple[float, float]:
    a = np.array([v for v in values if v is not None], dtype=float)
    return (float(a.mean()), float(a.std())) if a.size else (float("nan"), float("nan"))


def summary_rows(runs: list[dict], columns=LIDAR_COLUMNS) -> list[dict]:
    rows = []
    for (env, algo), group in sorted(group_runs(runs).items()):
        row = {"env": env, "algo": algo, "seeds": len(group)}
        for c in columns:
            row[c] = _cell([g["metrics"].get(c) for g in group])
        rows.append(row)
    return rows


def _fmt(x: float) -> str:
    return "—" if np.isnan(x) else (f"{x:.0f}" if abs(x) >= 1000 else f"{x:.3f}")


def markdown_table(rows: list[dict], columns=LIDAR_COLUMNS) -> str:
    head = "| env | algo | seeds | " + " | ".join(columns) + " |"
    sep = "|---|---|---:|" + "---:|" * len(columns)
    lines = [head, sep]
    for r in rows:
        cells = [f"{_fmt(r[c][0])} ± {_fmt(r[c][1])}" if not np.isnan(r[c][0]) else "—" for c in columns]
        lines.append(f"| {r['env']} | {r['algo']} | {r['seeds']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def latex_table(rows: list[dict], columns=LIDAR_COLUMNS) -> str:
    names = [c.replace("_", r"\_") for c in columns]
    lines = [r"\begin{tabular}{ll" + "c" * len(columns) + "}", r"\toprule",
             "Env & Method & " + " & ".join(names) + r" \\", r"\midrule"]
    for r in rows:
        cells = [f"${_fmt(r[c][0])} \\pm {_fmt(r[c][1])}$" if not np.isnan(r[c][0]) else "--" for c in columns]
        lines.append(f"{r['env']} & {r['algo']} & " + " & ".join(cells) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}"]
    return "\n".join(lines)


def curve_band(group: list[dict], key: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, int] | None:
    """``(x, mean, std, seeds)`` of column ``key`` of ``progress.csv`` over a group's runs (cut
    to the shortest curve), against env steps; ``None`` where no run has it."""
    series = []
    for g in group:
        pts = [(float(r["env_steps"]), float(r[key])) for r in g["curve"] if r.get(key) not in (None, "")]
        if pts:
            series.append(np.array(pts))
    if not series:
        return None
    n = min(len(s) for s in series)
    ys = np.stack([s[:n, 1] for s in series])
    return series[0][:n, 0], ys.mean(0), ys.std(0), len(series)


def plot_curves(runs: list[dict], path: str | Path, keys=("eval/success_rate", "eval/reward")) -> None:
    """Learning curves (mean ± std band over the seeds of each group) against env steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(keys), figsize=(5 * len(keys), 3.6))
    for ax, key in zip(np.atleast_1d(axes), keys, strict=True):
        for (env, algo), group in sorted(group_runs(runs).items()):
            band = curve_band(group, key)
            if band is None:
                continue
            x, m, sd, seeds = band
            ax.plot(x, m, label=f"{env} {algo} ({seeds} seeds)")
            ax.fill_between(x, m - sd, m + sd, alpha=0.25)
        ax.set_xlabel("env steps")
        ax.set_ylabel(key.split("/")[-1])
        ax.grid(alpha=0.3)
    np.atleast_1d(axes)[0].legend(fontsize=7)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_success_vs_reward(runs: list[dict], path: str | Path, extra: dict[str, dict] | None = None) -> None:
    """The LiDAR-suite scatter: success rate against reward, one point per run (and baselines)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.5, 3.6))
    for (env, algo), group in sorted(group_runs(runs).items()):
        ax.scatter([g["metrics"]["reward"] for g in group], [g["metrics"]["success_rate"] for g in group],
                   label=f"{env} {algo}")
    for name, m in (extra or {}).items():
        ax.scatter([m["reward"]], [m["success_rate"]], marker="x", label=name)
    ax.set_xlabel("reward")
    ax.set_ylabel("success rate")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def uniform_baselines(runs: list[dict], columns=LIDAR_COLUMNS) -> list[dict]:
    """Uniformly random skills on each env's evaluation episodes (same seeds and env args as the
    runs), as table rows."""
    from ..rollout import run_episodes

    rows = []
    first_of_env = {}
    for (env, _), group in sorted(group_runs(runs).items()):
        first_of_env.setdefault(env, group)  # one baseline per env, whatever the algorithms
    for env, group in first_of_env.items():
        cfg = group[0]["metrics"].get("run", {}).get("config", {})
        res = run_episodes(env, episodes=cfg.get("eval_episodes", 32), seed=cfg.get("eval_seed", 10_000),
                           env_args=cfg.get("env_args", {}))
        rows.append({"env": env, "algo": "uniform skills", "seeds": 1,
                     **{c: (_num(res.metrics.get(c)), 0.0) for c in columns}, "metrics": res.metrics})
    return rows


def write_report(run_dirs: list[str], out_dir: str | Path, baselines: dict[str, dict] | None = None,
                 uniform: bool = False, doc: str | Path | None = None, command: str | None = None) -> dict:
    """Markdown + LaTeX tables and the plots of a set of runs; returns the written paths.

    ``baselines``: extra named metric dicts (one row each); ``uniform``: add uniform-skill rows
    per env; ``doc``: also write a Markdown document (table, plots, per-run numbers, command).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    runs = [load_run(d) for d in run_dirs]
    columns = DRIVING_RUN_COLUMNS if all(r["env"].startswith("metadrive-") for r in runs) else LIDAR_COLUMNS
    rows = summary_rows(runs, columns)
    extra = []
    if baselines:
        extra += [{"env": runs[0]["env"], "algo": name, "seeds": 1,
                   **{c: (_num(m.get(c)), 0.0) for c in columns}}
                  for name, m in baselines.items()]
    if uniform:
        extra += uniform_baselines(runs, columns)
    rows = sorted(rows + extra, key=lambda r: (r["env"], r["algo"] == "uniform skills"))
    md = markdown_table(rows, columns)
    paths = {"markdown": out / "table.md", "latex": out / "table.tex", "curves": out / "curves.png",
             "scatter": out / "success_vs_reward.png"}
    paths["markdown"].write_text(md + "\n")
    paths["latex"].write_text(latex_table(rows, columns) + "\n")
    plot_curves(runs, paths["curves"])
    points = {f"{r['env']} {r['algo']}": r["metrics"] for r in extra if "metrics" in r}
    points.update(baselines or {})
    plot_success_vs_reward(runs, paths["scatter"], points)
    if doc is not None:
        doc = Path(doc)
        rel = lambda p: os.path.relpath(p, doc.parent)  # noqa: E731 - image links relative to the document
        lines = ["# Results", "", "Produced by `hmarl report` from the runs' own `eval.json` / `progress.csv`",
                 "(evaluation: greedy policy on the fixed evaluation episodes; mean ± std over seeds).", ""]
        if command:
            lines += ["Reproduce:", "", "```bash", command, "```", ""]
        lines += [md, "", f"![learning curves]({rel(paths['curves'])})",
                  f"![success vs reward]({rel(paths['scatter'])})", "", "Runs:", ""]
        for r in runs:
            m = r["metrics"]
            lines.append(f"- `{r['dir']}` (seed {r['seed']}): success {m['success_rate']:.3f}, safety (exact) "
                         f"{m['safety_rate_exact']:.3f}, reward {m['reward']:.3f}, env steps "
                         f"{m.get('run', {}).get('env_steps', '?')} (final success first reached at "
                         f"{m['steps_to_final_success'] or '—'})")
        doc.write_text("\n".join(lines) + "\n")
        paths["doc"] = doc
    return {k: str(v) for k, v in paths.items()}


#: The paper's "uniform high-level" ablation (HMARL-CBF on-policy, success rate; the low level is
#: trained there, the QP parameters are at their defaults here), from PAPER_RESULTS.md.
PAPER_UNIFORM_SUCCESS = {"merging": 0.94, "intersection": 0.86, "roundabout": 0.68, "bottleneck": 0.65,
                         "tollgate": 0.91}
DRIVING_COLUMNS = ["success_rate", "crash_rate", "out_of_road_rate", "timeout_rate", "spawned", "crashes_infeasible_qp",
                   "crashes_spawn", "crashes_model_mismatch", "qp_infeasible_rate", "min_barrier", "violations"]


def rollout_table(json_paths: list[str]) -> str:
    """Markdown table of driving-suite rollout JSONs (``hmarl rollout --json``), one row per file,
    with the paper's uniform-high-level success beside ours."""
    import json

    head = ["env", "agents", "policy", "episodes", *DRIVING_COLUMNS, "paper uniform success"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for path in json_paths:
        d = json.loads(Path(path).read_text())
        cfg = d["config"]
        scenario = cfg["env"].removeprefix("metadrive-")
        cells = [cfg["env"], str(cfg["n_agents"]), cfg["policy"], str(cfg["episodes"])]
        for c in DRIVING_COLUMNS:
            v = d.get(c)
            cells.append("—" if v is None else (f"{v:.0f}" if c in ("spawned", "violations") or c.startswith("crashes")
                                                else f"{v:.3f}"))
        cells.append(f"{PAPER_UNIFORM_SUCCESS[scenario]:.2f}" if scenario in PAPER_UNIFORM_SUCCESS else "—")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n\n" + cause_table(json_paths)


def cause_table(json_paths: list[str]) -> str:
    """Markdown table of the failure taxonomy of driving-suite rollout JSONs: one row per file,
    one column per ``result/cause`` or ``result/place`` any file has (rates over the vehicles
    spawned; ``—``: no such failure)."""
    import json

    rows = [json.loads(Path(p).read_text()) for p in json_paths]
    keys = sorted({k for d in rows for k in d.get("causes", {})})
    head = ["env", "policy", "spawned", *keys]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for d in rows:
        causes = d.get("causes", {})
        cells = [d["config"]["env"], d["config"]["policy"], f"{d.get('spawned', 0):.0f}"]
        cells += [f"{causes[k]:.3f}" if k in causes else "—" for k in keys]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
