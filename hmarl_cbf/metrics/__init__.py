"""The one place where reported numbers are computed (METRICS.md)."""

from .episode import EpisodeRecorder
from .lidar import LidarEpisodeMetrics
from .safety import SafetyDiagnostics, all_safe, covered_violations

__all__ = ["EpisodeRecorder", "LidarEpisodeMetrics", "SafetyDiagnostics", "all_safe", "covered_violations"]
