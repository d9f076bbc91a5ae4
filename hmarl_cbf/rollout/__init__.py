"""Rollouts: policies and episode collection through skills and the safety layer."""

from .episodes import RolloutResult, run_episodes
from .policies import POLICIES, UniformSkillPolicy

__all__ = ["POLICIES", "RolloutResult", "UniformSkillPolicy", "run_episodes"]
