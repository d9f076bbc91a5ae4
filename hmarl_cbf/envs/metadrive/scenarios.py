"""The driving scenarios: MetaDrive's multi-agent envs (and our merging env) by name.

Every scenario class is a MetaDrive ``MultiAgentMetaDrive`` subclass with two additions that
change nothing of MetaDrive's behaviour: respawn places are drawn from a generator we seed,
so that an episode is reproducible from its seed (:class:`SeededRespawn`; MetaDrive draws
them from fresh OS entropy), and the state of every vehicle at its termination is kept for
the failure taxonomy (:class:`EndStates`).
MetaDrive is imported lazily: the module can be imported without it.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass


@dataclass(frozen=True)
class Scenario:
    """A driving scenario.

    Attributes:
        name: short name (``metadrive-<name>`` in the env registry).
        metadrive_class: ``module:Class`` of the MetaDrive env it builds on.
        paper_agents: the paper's number of agents (default ``num_agents``).
        lidar_range: MetaDrive's lidar range in this scenario [m] (observations).
    """

    name: str
    metadrive_class: str
    paper_agents: int
    lidar_range: float = 40.0


SCENARIOS: dict[str, Scenario] = {
    s.name: s
    for s in (
        Scenario("merging", "hmarl_cbf.envs.metadrive.merging:MultiAgentMergingEnv", 15),
        Scenario("intersection", "metadrive.envs.marl_envs.marl_intersection:MultiAgentIntersectionEnv", 30),
        Scenario("roundabout", "metadrive.envs.marl_envs.marl_inout_roundabout:MultiAgentRoundaboutEnv", 30),
        Scenario("bottleneck", "metadrive.envs.marl_envs.marl_bottleneck:MultiAgentBottleneckEnv", 25),
        Scenario("tollgate", "metadrive.envs.marl_envs.marl_tollgate:MultiAgentTollgateEnv", 40, 20.0),
    )
}


class SeededRespawn:
    """Mixin: MetaDrive reads ``_DEBUG_RANDOM_SEED`` at every respawn to seed the choice of the
    spawn place (``None`` = OS entropy); here every read draws a fresh seed from our generator."""

    _hmarl_rng = None

    @property
    def _DEBUG_RANDOM_SEED(self):  # noqa: N802 - MetaDrive's name
        return None if self._hmarl_rng is None else int(self._hmarl_rng.integers(2**31 - 1))

    @_DEBUG_RANDOM_SEED.setter
    def _DEBUG_RANDOM_SEED(self, value):  # noqa: N802
        pass

    def seed_respawns(self, seed: int) -> None:
        import numpy as np

        self._hmarl_rng = np.random.default_rng(seed)


class EndStates:
    """Mixin: keeps, for every vehicle whose done test fires, what MetaDrive saw at that moment
    (``end_states[vehicle_id]``): position, speed, lane index, and which of MetaDrive's
    out-of-road tests fired (off every lane, on a continuous white / yellow line, on the
    sidewalk, through the tollgate too fast). The vehicle may be recycled right after, so this
    is the only place to read it."""

    def _left_toll_too_fast(self, vehicle_id) -> bool:
        """The tollgate's rule: out of road for passing its booths in under ``min_pass_steps``."""
        stay = getattr(self, "stay_time_manager", None)
        if stay is None or vehicle_id not in stay.entry_time or vehicle_id not in stay.exit_time:
            return False
        passed = stay.exit_time[vehicle_id] - stay.entry_time[vehicle_id]
        return passed < self.config["vehicle_config"]["min_pass_steps"]

    def done_function(self, vehicle_id):
        done, done_info = super().done_function(vehicle_id)
        if done:
            v = self.agents[vehicle_id]
            if not hasattr(self, "end_states"):
                self.end_states = {}
            self.end_states[vehicle_id] = {
                "position": tuple(float(c) for c in v.position), "speed": float(v.speed),
                "lane_index": v.lane_index, "lane": v.lane,
                "off_lane": not v.on_lane, "white_line": bool(v.on_white_continuous_line),
                "yellow_line": bool(v.on_yellow_continuous_line), "sidewalk": bool(v.crash_sidewalk),
                "toll_too_fast": self._left_toll_too_fast(vehicle_id)}
        return done, done_info


_CLASSES: dict[str, type] = {}


def scenario_class(name: str) -> type:
    """The seeded MetaDrive env class of scenario ``name`` (imports MetaDrive)."""
    if name not in _CLASSES:
        module, cls = SCENARIOS[name].metadrive_class.split(":")
        base = getattr(importlib.import_module(module), cls)
        _CLASSES[name] = type(f"Seeded{cls}", (SeededRespawn, EndStates, base), {})
    return _CLASSES[name]
