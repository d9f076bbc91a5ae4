"""The one place where reported numbers are computed (METRICS.md)."""

from .lidar import LidarEpisodeMetrics
from .safety import SafetyDiagnostics

__all__ = ["LidarEpisodeMetrics", "SafetyDiagnostics"]
