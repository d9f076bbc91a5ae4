"""Skill transfer (``init_low_level``, ``freeze_low_level``): a new run starts from another
run's low level, frozen (only its high level learns) or fine-tuned; a low level that does not
fit, a missing source or a frozen off-policy run is one clear line."""

from __future__ import annotations

import pytest
import torch

from hmarl_cbf.cli import main
from hmarl_cbf.config import ConfigError, load_config
from hmarl_cbf.train import LOW_LEVEL_PREFIXES, build, train


def _cfg(**over):
    pairs = ["env=lidar-target", "num_envs=2", "env_args.max_steps=8", "env_args.n_agents=3", "total_env_steps=16",
             "eval_every=1", "eval_episodes=2", "checkpoint_every=1", "ppo.epochs=1", "ppo.minibatches=2"]
    return load_config(overrides=pairs + [f"{k}={v}" for k, v in over.items()])


def _agent_state(run):
    return torch.load(sorted((run / "checkpoints").glob("iter_*.pt"))[-1], weights_only=True)["agent"]


def _low(state):
    return {k: v for k, v in state.items() if k.startswith(LOW_LEVEL_PREFIXES)}


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    run = tmp_path_factory.mktemp("src") / "run"
    train(_cfg(seed=3, total_env_steps=32), run, progress=False)
    return run


def test_a_frozen_transferred_low_level_stays_the_sources_while_the_high_level_learns(source, tmp_path):
    run = tmp_path / "frozen"
    assert main(["train", "--run-dir", str(run), "--init-low-level", str(source), "--freeze-low-level",
                 "env=lidar-target", "num_envs=2", "env_args.max_steps=8", "env_args.n_agents=3",
                 "total_env_steps=16", "eval_every=1", "eval_episodes=2", "ppo.epochs=1", "ppo.minibatches=2"]) == 0
    src = torch.load(source / "checkpoints" / "best.pt", weights_only=True)["agent"]
    got = _agent_state(run)
    low = _low(src)
    assert low and all(torch.equal(got[k], v) for k, v in low.items())
    fresh = build(_cfg())[3].state_dict()
    assert any(not torch.equal(got[k], fresh[k]) for k in got if k.startswith("skill_actor."))


def test_a_fine_tuned_low_level_starts_from_the_sources_and_moves(source, tmp_path):
    cfg = _cfg(init_low_level=str(source / "checkpoints" / "best.pt"))
    env, skills, layer, agent = build(cfg)
    env.close()
    run = tmp_path / "tuned"
    train(cfg, run, progress=False)
    src = _low(torch.load(source / "checkpoints" / "best.pt", weights_only=True)["agent"])
    got = _agent_state(run)
    assert any(not torch.equal(got[k], v) for k, v in src.items() if k.startswith("qp_actor."))


def test_transfer_errors_are_one_clear_line(source, tmp_path, capsys):
    base = ["env_args.max_steps=8", "num_envs=2", "total_env_steps=16", "eval_every=1", "eval_episodes=2"]
    nowhere = str(tmp_path / "nowhere")
    cases = [(["--init-low-level", nowhere, "env=lidar-target", "env_args.n_agents=3"], "does not exist"),
             (["--init-low-level", str(source), "env=lidar-target", "env_args.n_agents=5"], "does not fit"),
             (["--freeze-low-level", "--algo", "hmarl-cbf-offpolicy", "env=lidar-target"], "on-policy")]
    for k, (args, words) in enumerate(cases):
        capsys.readouterr()
        assert main(["train", "--run-dir", str(tmp_path / f"r{k}"), *args, *base]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and words in err[0], err
    with pytest.raises(ConfigError):
        build(_cfg(freeze_low_level="true", algo="hmarl-cbf-offpolicy"))
