"""The LiDAR suite (DGPPO's envs, natively batched in torch)."""

from .base import LidarEnv, LidarEnvConfig
from .bicycle_target import LidarBicycleTarget
from .spread import LidarSpread
from .target import LidarTarget

__all__ = ["LidarBicycleTarget", "LidarEnv", "LidarEnvConfig", "LidarSpread", "LidarTarget"]
