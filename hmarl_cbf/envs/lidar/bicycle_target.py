"""``lidar-bicycle-target``: ``lidar-target`` with DGPPO's bicycle agents (LidarBicycleTarget)."""

from __future__ import annotations

from .agents import BicycleAgents
from .target import AssignedGoals


class LidarBicycleTarget(AssignedGoals, BicycleAgents):
    """The Target task with bicycles; initial heading ``~ U[0, 2π)``."""

    name = "lidar-bicycle-target"
