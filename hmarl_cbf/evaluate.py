"""``hmarl eval``: evaluate a run directory's checkpoint on its fixed evaluation seeds, or on
any other seed (``--seed``: held-out episodes).

Everything comes from the run directory (``config.yaml`` + ``checkpoints/``); env
arguments may be overridden for generalisation tests (the paper's: another ``n_agents``, or
more obstacles). Only the actors are loaded, and the observation size must stay the same:
train with ``env_args.obs_neighbors`` at most the smaller agent count − 1 (Spread's
observation holds every goal, so it cannot change ``n_agents``).
"""

from __future__ import annotations

import json
from pathlib import Path

from .config import load_config, to_dict
from .train import build, evaluate_agent, latest_checkpoint, load_checkpoint


def evaluate_run(run_dir: str | Path, episodes: int | None = None, env_overrides: dict | None = None,
                 checkpoint: str = "best", keep_trajectories: bool = False, seed: int | None = None):
    """``RolloutResult`` of the run's ``best`` (or ``last``) checkpoint, greedy policy, on the
    episodes of ``seed`` (default: the run's ``eval_seed``; the JSON's ``config.seed`` says which)."""
    run_dir = Path(run_dir)
    if not (run_dir / "config.yaml").exists():
        raise FileNotFoundError(f"{run_dir} is not a run directory (no config.yaml); train one with `hmarl train`")
    cfg = load_config(run_dir / "config.yaml")
    if env_overrides:
        cfg.env_args = {**cfg.env_args, **env_overrides}
    path = run_dir / "checkpoints" / "best.pt" if checkpoint == "best" else latest_checkpoint(run_dir)
    if checkpoint == "best" and not path.exists():
        path = latest_checkpoint(run_dir)
    if path is None or not path.exists():
        raise FileNotFoundError(f"{run_dir} has no checkpoint yet")
    train_cfg = load_config(run_dir / "config.yaml")
    cfg.num_envs = 1
    if seed is not None:
        cfg.eval_seed = int(seed)
    _, _, _, agent = build(cfg)
    payload = load_checkpoint(path, agent, cfg, actors_only=True)
    result = evaluate_agent(agent, cfg, episodes or cfg.eval_episodes, keep_trajectories=keep_trajectories)
    result.info["checkpoint"] = str(path)
    result.info["run"] = {"dir": str(run_dir), "config": to_dict(train_cfg), "iterations": payload["iteration"],
                          "env_steps": payload["env_steps"], "env_overrides": dict(env_overrides or {})}
    return result


def write_json(result, path: str | Path) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(result.to_json(), indent=2))
