"""``lidar-target``: every agent reaches its own goal (double integrator; DGPPO's LidarTarget)."""

from __future__ import annotations

import torch

from .agents import DoubleIntegratorAgents
from .base import LidarEnv


class AssignedGoals(LidarEnv):
    """The Target task: agent ``i`` has goal ``i``; ``d_i = ‖p_i − g_i‖``."""

    def goal_distance(self) -> torch.Tensor:
        return (self.states[..., :2] - self.goals).norm(dim=-1)

    def agent_goals(self) -> torch.Tensor:
        return self.goals


class LidarTarget(AssignedGoals, DoubleIntegratorAgents):
    name = "lidar-target"
