"""The one place where reported numbers are computed (METRICS.md)."""

from .lidar import LidarEpisodeMetrics
from .safety import SafetyDiagnostics, all_safe, covered_violations

__all__ = ["LidarEpisodeMetrics", "SafetyDiagnostics", "all_safe", "covered_violations"]
