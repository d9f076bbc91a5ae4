"""Batched multi-agent environments: the interface, the registry, and the suites."""

from .base import BatchedMultiAgentEnv, EnvArgumentError, StepResult
from .registry import EnvEntry, env_names, get_env_entry, make_env, register_env

__all__ = ["BatchedMultiAgentEnv", "EnvArgumentError", "EnvEntry", "StepResult", "env_names",
           "get_env_entry", "make_env", "register_env"]
