"""Skills: the high-level action space and its bookkeeping."""

from .base import Skill, SkillSet
from .lidar import LidarSkillConfig, lidar_skills

__all__ = ["LidarSkillConfig", "Skill", "SkillSet", "lidar_skills"]
