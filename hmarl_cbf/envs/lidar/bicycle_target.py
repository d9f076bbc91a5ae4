"""``lidar-bicycle-target``: ``lidar-target`` with DGPPO's bicycle agents (LidarBicycleTarget)."""

from __future__ import annotations

import torch

from .agents import BicycleAgents


class LidarBicycleTarget(BicycleAgents):
    """Agent ``i`` has goal ``i``; ``d_i = ‖p_i − g_i‖``; initial heading ``~ U[0, 2π)``."""

    name = "lidar-bicycle-target"

    def goal_distance(self) -> torch.Tensor:
        return (self.states[..., :2] - self.goals).norm(dim=-1)

    def agent_goals(self) -> torch.Tensor:
        return self.goals
