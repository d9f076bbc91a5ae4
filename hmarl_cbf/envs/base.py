"""The batched multi-agent environment interface every env of the project implements.

All tensors are ``[batch_envs, n_agents, ...]`` (``B`` environments stepped together, ``N``
agent slots, an ``alive`` mask for slots that are empty). One ``step`` advances every env
by one step; envs whose episode ended are reset with :meth:`BatchedMultiAgentEnv.reset`
and an ``env_mask`` (partial reset), so a rollout never stops for one env.
"""

from __future__ import annotations

import dataclasses
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from ..names import did_you_mean
from ..safety.dropout import drop_constraints


@dataclass
class StepResult:
    """What :meth:`BatchedMultiAgentEnv.step` returns.

    Attributes:
        obs: ``[B, N, obs_dim]`` observation of the post-step state.
        reward: ``[B]`` shared team reward of the step.
        cost: ``[B, N, n_cost]`` per-agent costs of the pre-step state (unsafe iff ``≥ 0``).
        done: ``[B]`` the episode ended by the task (terminal state).
        truncated: ``[B]`` the episode ended by the time limit.
        info: extra per-step tensors (documented by each env).
    """

    obs: torch.Tensor
    reward: torch.Tensor
    cost: torch.Tensor
    done: torch.Tensor
    truncated: torch.Tensor
    info: dict[str, Any] = field(default_factory=dict)


class EnvArgumentError(ValueError):
    """An environment got an unknown or invalid argument."""


def build_config(config_cls, kwargs: dict[str, Any], env_name: str):
    """Instantiate a config dataclass from keyword arguments, rejecting unknown keys.

    String values (from ``--env-arg key=value``) are converted to the field's type.
    """
    fields = {f.name: f for f in dataclasses.fields(config_cls)}
    for key in kwargs:
        if key not in fields:
            raise EnvArgumentError(
                f"{env_name}: unknown argument {key!r}{did_you_mean(key, fields)} (valid: {', '.join(sorted(fields))})"
            )
    values = {}
    for key, value in kwargs.items():
        values[key] = _convert(value, fields[key], env_name)
    cfg = config_cls(**values)
    cfg.validate()
    return cfg


def _convert(value, f: dataclasses.Field, env_name: str):
    if not isinstance(value, str):
        return value
    kind = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
    try:
        if kind.startswith("int"):
            return int(value)
        if kind.startswith("float"):
            return float(value)
        if kind.startswith("bool"):
            if value.lower() not in ("true", "false", "1", "0"):
                raise ValueError(value)
            return value.lower() in ("true", "1")
        if kind.startswith("tuple"):
            return tuple(float(v) for v in value.strip("()[]").split(","))
    except ValueError as err:
        raise EnvArgumentError(f"{env_name}: argument {f.name}={value!r} is not a valid {kind}") from err
    return value


class BatchedMultiAgentEnv(ABC):
    """A batch of ``num_envs`` multi-agent environments stepped together.

    Subclasses set ``name``, ``n_agents``, ``obs_dim``, ``state_dim`` (global state for
    centralised critics), ``action_dim``, ``n_cost`` / ``cost_names`` and ``max_steps``.
    An episode ends when ``StepResult.done`` says so; ``episode_limit`` is the most steps it can
    take (``max_steps`` unless the env's episodes run on past it, as MetaDrive's do).
    """

    name: str
    n_agents: int
    obs_dim: int
    global_state_dim: int
    action_dim: int
    cost_names: tuple[str, ...]
    max_steps: int
    #: the safety layer's families that keep an agent inside its space (the LiDAR arena walls and
    #: obstacles, MetaDrive's road boundary): what the ``constraint_dropout`` ablation drops
    boundary_families: tuple[str, ...] = ()

    def __init__(self, num_envs: int, device: str | torch.device = "cpu", dtype=torch.float32):
        if num_envs < 1:
            raise EnvArgumentError(f"num_envs must be >= 1, got {num_envs}")
        self.num_envs, self.device, self.dtype = num_envs, torch.device(device), dtype
        self.generator = torch.Generator(device=self.device)

    @property
    def episode_limit(self) -> int:
        return self.max_steps

    @property
    def n_cost(self) -> int:
        return len(self.cost_names)

    def seed(self, seed: int) -> None:
        """Seed the env's random generator (all later resets follow from it)."""
        self.generator.manual_seed(int(seed))

    def _with_dropout(self, inputs):
        """``inputs`` after the env argument ``constraint_dropout`` (the paper's ablation): each
        agent's :attr:`boundary_families` rows masked with that probability, drawn from the env's
        generator at every call; unchanged at 0 (the default)."""
        return drop_constraints(inputs, self.boundary_families, self.cfg.constraint_dropout, self.generator)

    @abstractmethod
    def reset(self, seed: int | None = None, env_mask: torch.Tensor | None = None) -> torch.Tensor:
        """Reset all envs (or those where ``env_mask [B]`` is true); returns ``obs [B, N, obs_dim]``."""

    @abstractmethod
    def step(self, action: torch.Tensor) -> StepResult:
        """Advance every env by one step with controls ``action [B, N, action_dim]``."""

    @abstractmethod
    def observation(self) -> torch.Tensor:
        """``[B, N, obs_dim]`` observation of the current state."""

    @abstractmethod
    def global_state(self) -> torch.Tensor:
        """``[B, global_state_dim]`` state for centralised critics."""

    def action_box(self) -> tuple[np.ndarray, np.ndarray]:
        """``([action_dim], [action_dim])``: the widest controls any state allows (``low``,
        ``high``; :meth:`control_bounds` is the state's own, within them)."""
        raise NotImplementedError(f"{self.name} does not state its action box")

    @property
    def alive(self) -> torch.Tensor:
        """``[B, N]`` bool: which agent slots hold an agent (all, for fixed-size envs)."""
        return torch.ones(self.num_envs, self.n_agents, dtype=torch.bool, device=self.device)

    @property
    def respawned(self) -> torch.Tensor:
        """``[B, N]`` bool: the slot got a new agent on the last step or reset (its skill must
        restart); never, for fixed-size envs."""
        flags = getattr(self, "_respawned", None)
        if flags is None:
            return torch.zeros(self.num_envs, self.n_agents, dtype=torch.bool, device=self.device)
        return flags

    def make_recorder(self):
        """The metrics recorder of this env's suite (:mod:`hmarl_cbf.metrics`)."""
        raise NotImplementedError

    def trajectory_frame(self) -> dict[str, torch.Tensor]:
        """Per-step tensors ``[B, N, ...]`` kept by rollouts with trajectories (positions, headings)."""
        raise NotImplementedError

    def trajectory_static(self) -> dict[str, Any]:
        """Per-episode data kept with trajectories (goals, obstacles, map, sizes)."""
        return {}

    def close(self) -> None:
        """Release worker processes or simulators (nothing for native envs)."""
        return None

    def check_action(self, action: torch.Tensor) -> torch.Tensor:
        """``action [B, N, action_dim]`` in the env's dtype; a clear error for a wrong shape or NaN."""
        self._check_action_shape(action)
        if not torch.isfinite(action).all():
            raise ValueError(self._not_finite_message())
        return action.to(self.dtype)

    def check_action_array(self, action: torch.Tensor) -> np.ndarray:
        """:meth:`check_action` as a float64 numpy array (for simulators that take numpy)."""
        self._check_action_shape(action)
        u = action.detach().cpu().numpy().astype(np.float64)
        if not np.isfinite(u).all():
            raise ValueError(self._not_finite_message())
        return u

    def _check_action_shape(self, action: torch.Tensor) -> None:
        shape = (self.num_envs, self.n_agents, self.action_dim)
        if tuple(action.shape) != shape:
            raise ValueError(f"{self.name}: action must have shape {shape}, got {tuple(action.shape)}")

    def _not_finite_message(self) -> str:
        return f"{self.name}: action contains NaN or inf; pass finite controls (the safety layer never returns NaN)"
