"""LiDAR-suite episode metrics (METRICS.md "LiDAR suite"), per env of a batch.

- ``safety_rate``: 1 − fraction of agents with some cost ``≥ 0`` in the episode, from the
  lidar-hit costs of the 128 pre-step states (DGPPO's definition and number);
  ``safety_rate_exact``: the same from exact geometry, over every visited state.
- ``reward``: sum of the shared team reward over the episode.
- ``success_rate``: fraction of agents that were never unsafe (lidar costs) and end within
  ``2r`` of their goal (Spread: of some goal); ``success_rate_exact``: never unsafe by exact
  geometry.
"""

from __future__ import annotations

import torch


class LidarEpisodeMetrics:
    """Accumulates one episode of a batch of ``B`` LiDAR envs."""

    def __init__(self, B: int, N: int, device=None):
        self.reward = torch.zeros(B, dtype=torch.float64, device=device)
        self.unsafe_lidar = torch.zeros(B, N, dtype=torch.bool, device=device)
        self.unsafe_exact = torch.zeros(B, N, dtype=torch.bool, device=device)

    def record_step(self, reward: torch.Tensor, cost: torch.Tensor) -> None:
        """``reward [B]`` and the pre-step ``cost [B, N, n_cost]`` of one env step."""
        self.reward += reward.double()
        self.unsafe_lidar |= (cost >= 0).any(-1)

    def record_state(self, clearances: dict[str, torch.Tensor]) -> None:
        """Exact clearances ``[B, N]`` of one visited state."""
        for c in clearances.values():
            self.unsafe_exact |= c < 0

    def per_env(self, final_goal_distance: torch.Tensor, agent_radius: float) -> dict[str, torch.Tensor]:
        """``[B]`` metrics; ``final_goal_distance [B, N]`` at the end of the episode."""
        at_goal = final_goal_distance <= 2 * agent_radius
        return {
            "safety_rate": 1.0 - self.unsafe_lidar.double().mean(1),
            "safety_rate_exact": 1.0 - self.unsafe_exact.double().mean(1),
            "reward": self.reward,
            "success_rate": (at_goal & ~self.unsafe_lidar).double().mean(1),
            "success_rate_exact": (at_goal & ~self.unsafe_exact).double().mean(1),
        }
