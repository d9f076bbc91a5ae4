"""Skills: the high-level action space and its bookkeeping."""

from .base import Skill, SkillSet
from .driving import DrivingSkillConfig, driving_skills
from .lidar import LidarSkillConfig, lidar_skills

__all__ = ["DrivingSkillConfig", "LidarSkillConfig", "Skill", "SkillSet", "driving_skills", "lidar_skills"]
