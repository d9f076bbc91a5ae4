"""The one place where reported numbers are computed (METRICS.md)."""

from .lidar import LidarEpisodeMetrics
from .safety import SafetyDiagnostics, covered_violations

__all__ = ["LidarEpisodeMetrics", "SafetyDiagnostics", "covered_violations"]
