"""Rollouts: policies and episode collection through skills and the safety layer."""

from .episodes import RolloutResult, run_episodes
from .policies import POLICIES, LearnedSkillPolicy, UniformSkillPolicy

__all__ = ["POLICIES", "LearnedSkillPolicy", "RolloutResult", "UniformSkillPolicy", "run_episodes"]
