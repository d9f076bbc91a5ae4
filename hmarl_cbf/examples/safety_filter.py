"""Stand-alone CBF safety filter on double integrators swapping places through the centre.

A nominal PD controller drives every agent straight to the antipodal point of a circle,
which makes them all collide in the centre; :meth:`SafetyLayer.certify` filters the
nominal controls. The run writes ``safety_filter.json`` (minimum pairwise distance, QP
infeasible / relaxed / fallback counts, with and without the filter) and a trajectory plot.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import torch

from ..safety import DoubleIntegrator, SafetyInputs, SafetyLayer, agent_distance, nearest_neighbors

AGENT_RADIUS = 0.05
DT = 0.03


def others_of(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Every other agent's state: ``x [B,N,nx]`` -> ``[B,N,N-1,nx]`` and its mask."""
    return nearest_neighbors(x, k=x.shape[1] - 1)


def make_layer() -> SafetyLayer:
    """Double integrators with an HOCBF on the distance to every other agent."""
    dyn = DoubleIntegrator(accel_gain=10.0, u_max=1.0)
    barrier = agent_distance("agents", min_distance=2 * AGENT_RADIUS, relative_degree=2,
                             alpha_default=5.0, margin_default=1.0)
    return SafetyLayer(dyn, [barrier], phi_max=10.0)


def nominal_control(x: torch.Tensor, goal: torch.Tensor, kp=4.0, kd=4.0) -> torch.Tensor:
    """PD control towards ``goal``: ``[B,N,4]``, ``[B,N,2]`` -> ``[B,N,2]`` in ``[-1, 1]``."""
    return (kp * (goal - x[..., :2]) - kd * x[..., 2:]).clamp(-1.0, 1.0)


def two_agent_head_on():
    """A layer, inputs and nominal controls for two agents closing head-on (self-check)."""
    layer = make_layer()
    x = torch.tensor([[[0.0, 0.0, 0.4, 0.0], [0.15, 0.0, -0.4, 0.0]]], dtype=torch.float64)
    others, mask = others_of(x)
    inputs = SafetyInputs(x=x, others={"agents": others}, masks={"agents": mask})
    return layer, inputs, torch.zeros(1, 2, 2, dtype=torch.float64)


def simulate(n_agents: int = 8, steps: int = 200, filtered: bool = True) -> dict:
    """Roll the swap scenario out; returns trajectories and safety statistics."""
    layer = make_layer()
    angles = torch.arange(n_agents, dtype=torch.float64) * 2 * math.pi / n_agents
    start = 0.75 + 0.6 * torch.stack([angles.cos(), angles.sin()], -1)
    goal = (1.5 - start).unsqueeze(0)
    x = torch.cat([start, torch.zeros_like(start)], -1).unsqueeze(0)
    traj, min_dist = [x[0, :, :2].clone()], math.inf
    counts = {"infeasible": 0, "relaxed": 0, "fallback": 0}
    for _ in range(steps):
        u = nominal_control(x, goal)
        if filtered:
            others, mask = others_of(x)
            u, info = layer.certify(SafetyInputs(x=x, others={"agents": others},
                                                 masks={"agents": mask}), u)
            for key in counts:
                counts[key] += int(getattr(info, key).sum())
        x = x + DT * layer.dynamics.xdot(x, u)
        d = torch.cdist(x[0, :, :2], x[0, :, :2]) + torch.eye(n_agents) * 1e9
        min_dist = min(min_dist, float(d.min()))
        traj.append(x[0, :, :2].clone())
    reached = float((x[0, :, :2] - goal[0]).norm(dim=-1).lt(4 * AGENT_RADIUS).float().mean())
    return {
        "filtered": filtered,
        "min_pairwise_distance": min_dist,
        "collision_distance": 2 * AGENT_RADIUS,
        "collided": min_dist < 2 * AGENT_RADIUS,
        "reached_goal_fraction": reached,
        "agent_steps": n_agents * steps,
        **{f"qp_{k}_count": v for k, v in counts.items()},
        "trajectory": torch.stack(traj).tolist(),
    }


def run_safety_filter_example(out_dir: str = "results/demo") -> dict:
    """Run filtered and unfiltered, print a summary, write JSON and a PNG."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    runs = {name: simulate(filtered=f) for name, f in (("nominal", False), ("filtered", True))}
    for name, r in runs.items():
        print(f"{name:>9}: min pairwise distance {r['min_pairwise_distance']:.4f} "
              f"(collision below {r['collision_distance']:.2f}), collided={r['collided']}, "
              f"reached goal {r['reached_goal_fraction']:.2f}, QP infeasible "
              f"{r['qp_infeasible_count']}, fallback {r['qp_fallback_count']}")
    summary = {k: {kk: vv for kk, vv in v.items() if kk != "trajectory"} for k, v in runs.items()}
    (out / "safety_filter.json").write_text(json.dumps(summary, indent=2))
    try:
        _plot(runs, out / "safety_filter.png")
    except ImportError:
        print("matplotlib not installed: skipped the plot")
    return summary


def _plot(runs: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 4.5))
    for ax, (name, r) in zip(axes, runs.items(), strict=True):
        traj = torch.tensor(r["trajectory"])  # [T, N, 2]
        for i in range(traj.shape[1]):
            ax.plot(traj[:, i, 0], traj[:, i, 1], lw=1.2, color=plt.cm.hsv(i / traj.shape[1]))
            ax.add_patch(plt.Circle(traj[-1, i].tolist(), AGENT_RADIUS, fill=False))
        ax.set_title(f"{name}: min distance {r['min_pairwise_distance']:.3f}")
        ax.set_xlim(0, 1.5)
        ax.set_ylim(0, 1.5)
        ax.set_aspect("equal")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    print(f"wrote {path}")
