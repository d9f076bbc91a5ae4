"""The paper's "fixed low-level parameters" ablation (``low_level=fixed``): every QP parameter at
the top of its box in training and evaluation, the low level never updated, the high level
learning; a misspelt value or an off-policy algorithm is one clear line."""

from __future__ import annotations

import pytest
import torch
from conftest import moved

from hmarl_cbf.config import ConfigError, load_config
from hmarl_cbf.train import build, train


def _cfg(**over):
    pairs = ["env=lidar-target", "low_level=fixed", "num_envs=2", "env_args.max_steps=8", "env_args.n_agents=3",
             "total_env_steps=16", "eval_every=1", "eval_episodes=2", "checkpoint_every=1", "ppo.epochs=1",
             "ppo.minibatches=2"]
    return load_config(overrides=pairs + [f"{k}={v}" for k, v in over.items()])


def test_fixed_parameters_are_the_top_of_the_box():
    env, skills, layer, agent = build(_cfg())
    try:
        gen = torch.Generator().manual_seed(0)
        obs = env.reset(seed=0)
        skills.start(env, agent.select_skills(obs, skills.availability(env), generator=gen)[0])
        low = agent.low_obs(obs, skills)
        for deterministic in (False, True):
            phi, _, logp = agent.sample_qp_parameters(low, deterministic, gen)
            assert torch.all(phi == layer.spec.phi_max) and torch.all(logp == 0)
        u, _ = layer(env.safety_inputs(skills.clf_targets()), phi)
        assert torch.isfinite(u).all()
    finally:
        env.close()


def test_only_the_high_level_learns(one_batch):
    agent, batch, gen = one_batch(_cfg())
    before = {k: v.clone() for k, v in agent.state_dict().items()}
    agent.update(batch, gen)
    assert moved(before, agent.state_dict()) == {"skill_actor": True, "high_critic": True, "qp_actor": False,
                                                 "low_critic": False}


def test_a_fixed_low_level_trains_and_evaluates(tmp_path):
    metrics = train(_cfg(), tmp_path / "run", progress=False)
    assert 0.0 <= metrics["safety_rate_exact"] <= 1.0


def test_bad_low_level_settings_fail_with_one_clear_line():
    with pytest.raises(ConfigError, match=r"unknown low_level 'fixd'; did you mean 'fixed'"):
        _cfg(low_level="fixd")
    with pytest.raises(ConfigError, match="low_level=fixed needs an on-policy algorithm"):
        build(_cfg(algo="hmarl-cbf-offpolicy"))
