"""Environments by name, with capability flags (tests iterate over every entry).

``make_env("lidar-target", num_envs=1024, n_agents=8)`` builds a batched env; unknown
names or arguments fail with a one-line error that lists what is valid.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from ..names import did_you_mean
from .base import BatchedMultiAgentEnv, EnvArgumentError


@dataclass(frozen=True)
class EnvEntry:
    """A registered environment.

    Attributes:
        name: registry name (``lidar-target``, ``metadrive-intersection``, ...).
        factory: ``factory(num_envs=..., device=..., seed=..., **env_args) -> env``.
        suite: ``"lidar"`` or ``"metadrive"``.
        dynamics: agent model (``"double_integrator"``, ``"bicycle"``, ...).
        requires: optional packages it needs (``()`` for the native envs).
        tags: free-form capability flags (``"assigned_goals"``, ``"coverage"``, ...).
    """

    name: str
    factory: Callable[..., BatchedMultiAgentEnv]
    suite: str
    dynamics: str
    requires: tuple[str, ...] = ()
    tags: tuple[str, ...] = field(default_factory=tuple)


_REGISTRY: dict[str, EnvEntry] = {}


def register_env(entry: EnvEntry) -> None:
    if entry.name in _REGISTRY:
        raise ValueError(f"environment {entry.name!r} is registered twice")
    _REGISTRY[entry.name] = entry


def env_names(suite: str | None = None) -> list[str]:
    """Registered names (of one suite if given), sorted."""
    return sorted(n for n, e in _REGISTRY.items() if suite is None or e.suite == suite)


def get_env_entry(name: str) -> EnvEntry:
    if name not in _REGISTRY:
        raise EnvArgumentError(f"unknown environment {name!r}{did_you_mean(name, _REGISTRY)} "
                               f"(registered: {', '.join(env_names())})")
    return _REGISTRY[name]


def make_env(name: str, num_envs: int = 1, device="cpu", seed: int = 0, **env_args) -> BatchedMultiAgentEnv:
    """Build the registered env ``name`` with ``num_envs`` parallel copies."""
    return get_env_entry(name).factory(num_envs=num_envs, device=device, seed=seed, **env_args)


def _register_builtin() -> None:
    from .lidar import LidarBicycleTarget, LidarSpread, LidarTarget

    register_env(EnvEntry("lidar-target", LidarTarget, "lidar", "double_integrator", tags=("assigned_goals",)))
    register_env(EnvEntry("lidar-spread", LidarSpread, "lidar", "double_integrator", tags=("coverage",)))
    register_env(EnvEntry("lidar-bicycle-target", LidarBicycleTarget, "lidar", "bicycle",
                          tags=("assigned_goals",)))
    from .metadrive import SCENARIO_ENVS

    for name, cls in SCENARIO_ENVS.items():
        register_env(EnvEntry(f"metadrive-{name}", cls, "metadrive", "frenet_bicycle", requires=("metadrive",),
                              tags=("respawn",)))


_register_builtin()
