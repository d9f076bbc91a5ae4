"""Safety diagnostics every rollout logs (METRICS.md "Safety diagnostics", both suites).

:class:`SafetyDiagnostics` accumulates, per env of a batch, the safety layer's QP flags and
the true barrier values (clearances ``≥ 0`` safe) of the visited states.
"""

from __future__ import annotations

import torch

from ..safety import SafetyInfo


class SafetyDiagnostics:
    """Per-env accumulators over one episode of a batch of ``B`` envs with ``N`` agents."""

    def __init__(self, B: int, N: int, device=None):
        z = lambda: torch.zeros(B, dtype=torch.float64, device=device)  # noqa: E731
        self.agent_steps = z()
        self.infeasible, self.relaxed, self.fallback = z(), z(), z()
        self.slack_sum, self.slack_count, self.relaxation_sum = z(), z(), z()
        self.solve_ms: list[float] = []
        self.min_barrier: dict[str, torch.Tensor] = {}
        self.violations = z()
        self.violations_when_feasible = z()
        self.states = z()
        self._N = N

    def record_qp(self, info: SafetyInfo, alive: torch.Tensor | None = None) -> None:
        """One safety-layer call (one env step of every env); ``alive [B, N]``: the slots that
        hold an agent (default: all)."""
        m = torch.ones_like(info.infeasible) if alive is None else alive.to(info.infeasible.device)
        self.agent_steps += m.sum(1)
        self.infeasible += (info.infeasible & m).sum(1)
        self.relaxed += (info.relaxed & m).sum(1)
        self.fallback += (info.fallback & m).sum(1)
        self.relaxation_sum += (info.relaxation * m).sum(1).double()
        if info.clf_slack.numel():
            self.slack_sum += (info.clf_slack.abs() * m.unsqueeze(-1)).sum((1, 2)).double()
            self.slack_count += m.sum(1) * info.clf_slack.shape[-1]
        self.solve_ms.append(info.solve_ms)

    def record_state(self, clearances: dict[str, torch.Tensor], covered: torch.Tensor | None) -> None:
        """The true clearances ``[B, N]`` of one visited state, per barrier family.

        ``covered [B, N]``: the agent is unsafe although the QPs of every agent involved
        (itself; for a collision of two agents, both) were feasible on the step that led
        here — a violation the CBF guarantee covers (``None`` for the initial state).
        """
        unsafe = None
        for name, c in clearances.items():
            c = c.double()
            m = c.amin(1)
            self.min_barrier[name] = torch.minimum(self.min_barrier[name], m) if name in self.min_barrier else m
            unsafe = (c < 0) if unsafe is None else unsafe | (c < 0)
        self.states += 1
        if unsafe is not None:
            self.violations += unsafe.sum(1)
            if covered is not None:
                self.violations_when_feasible += (unsafe & covered).sum(1)

    def per_env(self) -> dict[str, torch.Tensor]:
        """``[B]`` values of METRICS.md's safety diagnostics (and a few more)."""
        steps = self.agent_steps.clamp(min=1)
        out = {
            "min_barrier": torch.stack(list(self.min_barrier.values()), -1).amin(-1) if self.min_barrier
            else torch.full_like(steps, torch.inf),
            "violations": self.violations,
            "violations_fraction": self.violations / (self.states * self._N).clamp(min=1),
            "violations_when_feasible": self.violations_when_feasible,
            "qp_infeasible_rate": self.infeasible / steps,
            "qp_fallback_rate": self.fallback / steps,
            "qp_relaxed_rate": self.relaxed / steps,
            "mean_slack": self.slack_sum / self.slack_count.clamp(min=1),
            "mean_relaxation": self.relaxation_sum / self.relaxed.clamp(min=1),
        }
        for name, m in self.min_barrier.items():
            out[f"min_barrier_{name}"] = m
        return out

    def mean_solve_ms(self) -> float:
        return float(sum(self.solve_ms) / max(1, len(self.solve_ms)))


def covered_violations(env, clearances: dict[str, torch.Tensor], feasible: torch.Tensor,
                       safe_before: torch.Tensor) -> torch.Tensor:
    """``[B, N]``: the unsafe states that the CBF guarantee (forward invariance) covers — the
    state before was safe for every agent involved and their QPs were feasible: an obstacle
    violation of such an agent, or a collision of two such agents (the reciprocal agent CBF
    needs both to take their share). ``safe_before [B, N]``: the agent was safe (all families)
    in the previous state; an overlap that began under an infeasible QP is not covered while
    the agents separate."""
    ok = feasible & safe_before
    pair = env.pairwise_distances() < 2 * env.cfg.agent_radius  # [B, N, N]
    both = ok.unsqueeze(2) & ok.unsqueeze(1)
    return ((clearances["obstacle"] < 0) & ok) | (pair & both).any(-1)


def all_safe(clearances: dict[str, torch.Tensor]) -> torch.Tensor:
    """``[B, N]``: every barrier family's clearance is ``≥ 0``."""
    out = None
    for c in clearances.values():
        out = (c >= 0) if out is None else out & (c >= 0)
    return out
