"""The one place where reported numbers are computed (METRICS.md)."""

from .driving import CRASH_CAUSES, DrivingRecorder, cause_rates, driving_rates
from .episode import EpisodeRecorder
from .lidar import LidarEpisodeMetrics
from .safety import SafetyDiagnostics, all_safe, covered_violations

__all__ = ["CRASH_CAUSES", "DrivingRecorder", "EpisodeRecorder", "LidarEpisodeMetrics", "SafetyDiagnostics",
           "all_safe", "cause_rates", "covered_violations", "driving_rates"]
