"""One episode of a batch, measured: the task metrics and the safety diagnostics together.

Evaluation rollouts and training collection both step an env and record the same numbers;
:class:`EpisodeRecorder` is that bookkeeping, read from the env's true state.
"""

from __future__ import annotations

import torch

from ..safety import SafetyInfo
from .lidar import LidarEpisodeMetrics
from .safety import SafetyDiagnostics, all_safe, covered_violations


class EpisodeRecorder:
    """Call :meth:`record_step` after every ``env.step`` (with the step's result and the safety
    layer's info); :attr:`clearances` holds the current state's true clearances."""

    def __init__(self, env):
        B, N = env.num_envs, env.n_agents
        self.env = env
        self.diag = SafetyDiagnostics(B, N, env.device)
        self.task = LidarEpisodeMetrics(B, N, env.device)
        self.clearances = env.clearances()
        self.diag.record_state(self.clearances, None)
        self.task.record_state(self.clearances)

    def record_step(self, res, info: SafetyInfo) -> None:
        safe_before = all_safe(self.clearances)
        self.diag.record_qp(info)
        self.task.record_step(res.reward, res.cost)
        self.clearances = self.env.clearances()
        self.diag.record_state(self.clearances, covered_violations(self.env, self.clearances, ~info.infeasible,
                                                                   safe_before))
        self.task.record_state(self.clearances)

    def per_env(self) -> dict[str, torch.Tensor]:
        """``[B]`` metrics of the episode (METRICS.md names), at its end."""
        env = self.env
        final = (env.states[..., :2] - env.agent_goals()).norm(dim=-1)
        return {**self.task.per_env(final, env.cfg.agent_radius), **self.diag.per_env()}
