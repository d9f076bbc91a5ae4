"""Helpers shared by the algorithm tests: one collected batch of a config, and which networks
an update moved."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture
def one_batch():
    """A factory ``cfg -> (agent, batch, generator)``: the config's agent and one batch collected
    from its env (reset with seed 0), with the generator that collected it (for the update)."""
    from hmarl_cbf.rollout.collector import collect
    from hmarl_cbf.train import build

    def make(cfg):
        env, skills, layer, agent = build(cfg)
        try:
            gen = torch.Generator().manual_seed(0)
            env.reset(seed=0)
            batch, _ = collect(env, skills, layer, agent, cfg, gen)
        finally:
            env.close()
        return agent, batch, gen

    return make


def moved(before: dict, after: dict, nets=("skill_actor", "high_critic", "qp_actor", "low_critic")) -> dict:
    """``{net: whether any of its tensors differs}`` between two state dicts."""
    return {net: any(not torch.equal(before[k], after[k]) for k in before if k.startswith(net + ".")) for net in nets}
