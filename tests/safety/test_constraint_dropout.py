"""The constraint-dropout ablation: each agent loses its boundary families' rows (LiDAR walls and
obstacles, MetaDrive's road boundary) with probability p per step, drawn from the env's seeded
generator; the top-level config key reaches the env in training and evaluation."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from hmarl_cbf.config import ConfigError, load_config
from hmarl_cbf.envs import EnvArgumentError, make_env
from hmarl_cbf.safety.dropout import drop_constraints
from hmarl_cbf.train import build, env_arguments


def test_each_agent_loses_all_its_boundary_rows_with_probability_p_and_nothing_else():
    env = make_env("lidar-target", num_envs=256, n_agents=8, n_obstacles=3)
    env.reset(seed=0)
    inputs = env.safety_inputs()
    assert drop_constraints(inputs, env.boundary_families, 0.0) is inputs
    ones = {name: torch.ones_like(m) for name, m in inputs.masks.items()}  # every row present
    full = dataclasses.replace(inputs, masks=ones)
    out = drop_constraints(full, env.boundary_families, 0.3, torch.Generator().manual_seed(2))
    assert torch.equal(out.masks["agents"], ones["agents"])  # the agents' rows stay
    kept = torch.stack([out.masks[name].flatten(2).all(-1) for name in env.boundary_families])  # [F, B, N]
    lost = torch.stack([~out.masks[name].flatten(2).any(-1) for name in env.boundary_families])
    assert torch.equal(kept | lost, torch.ones_like(kept))  # all of a family's rows, or none
    assert torch.equal(lost, lost[:1].expand_as(lost))  # one draw per agent for all the families
    assert abs(float(lost[0].float().mean()) - 0.3) < 0.02
    real = drop_constraints(inputs, env.boundary_families, 0.3, torch.Generator().manual_seed(2))
    for name in env.boundary_families:  # on the env's own masks: the same draw, nothing added
        assert torch.equal(real.masks[name], inputs.masks[name] & out.masks[name])
    assert all(torch.equal(inputs.masks[k], env.safety_inputs().masks[k]) for k in inputs.masks)  # input untouched


def test_the_env_argument_and_the_config_key():
    env = make_env("lidar-target", num_envs=32, n_agents=4, constraint_dropout=0.5)
    env.reset(seed=0)
    a = env.safety_inputs()
    env.reset(seed=0)
    b = env.safety_inputs()
    assert all(torch.equal(a.masks[k], b.masks[k]) for k in a.masks)  # reproducible from the env's seed
    plain = make_env("lidar-target", num_envs=32, n_agents=4)
    plain.reset(seed=0)
    ref = plain.safety_inputs()
    assert any(not torch.equal(a.masks[k], ref.masks[k]) for k in env.boundary_families)
    cfg = load_config(overrides=["env=lidar-target", "num_envs=2", "env_args.n_agents=3", "constraint_dropout=0.5"])
    assert env_arguments(cfg)["constraint_dropout"] == 0.5
    built = build(cfg)[0]
    assert built.cfg.constraint_dropout == 0.5
    built.close()
    with pytest.raises(ConfigError, match=r"constraint_dropout must lie in \[0, 1\)"):
        load_config(overrides=["constraint_dropout=1.0"])
    with pytest.raises(EnvArgumentError, match="constraint_dropout"):
        make_env("lidar-target", constraint_dropout=-0.1)


def test_metadrive_drops_the_road_boundary():
    env = make_env("metadrive-merging", processes=False, n_agents=4, max_steps=20, constraint_dropout=0.9)
    try:
        env.reset(seed=0)
        assert env.boundary_families == ("road",)
        seen = [env.safety_inputs().masks["road"] for _ in range(5)]
        alive = torch.as_tensor(env._np["alive"])
        assert any((~m.any(-1) & alive).any() for m in seen)  # some live vehicle lost its road rows
    finally:
        env.close()
