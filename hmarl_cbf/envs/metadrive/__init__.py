"""The driving suite: MetaDrive's multi-agent scenarios (and our merging scenario) on the real
simulator, behind the batched interface (:class:`MetaDriveEnv`). MetaDrive itself is imported
only inside the worker processes, so this package imports without it."""

from .action_map import ActionMap
from .assets import asset_mode, prepare_assets
from .env import SCENARIO_ENVS, MetaDriveEnv, MetaDriveEnvConfig
from .scenarios import SCENARIOS

__all__ = ["SCENARIOS", "SCENARIO_ENVS", "ActionMap", "MetaDriveEnv", "MetaDriveEnvConfig", "asset_mode",
           "prepare_assets"]
