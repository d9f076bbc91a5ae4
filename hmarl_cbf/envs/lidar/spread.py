"""``lidar-spread``: the agents cover all goals together (double integrator; DGPPO's LidarSpread)."""

from __future__ import annotations

import torch

from .agents import DoubleIntegratorAgents


class LidarSpread(DoubleIntegratorAgents):
    """Goals are unassigned: ``d_j = min_i ‖g_j − p_i‖`` per goal; every agent sees all goals."""

    name = "lidar-spread"
    goal_slots_all = True

    def goal_distance(self) -> torch.Tensor:
        return torch.cdist(self.goals, self.states[..., :2]).amin(-1)

    def agent_goals(self) -> torch.Tensor:
        d = torch.cdist(self.states[..., :2], self.goals)  # [B, N agents, N goals]
        idx = d.argmin(-1, keepdim=True).unsqueeze(-1).expand(-1, -1, 1, 2)
        return self.goals.unsqueeze(1).expand(-1, self.n_agents, -1, -1).gather(2, idx).squeeze(2)
