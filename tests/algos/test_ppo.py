"""The on-policy update's scale handling: the critics' return normaliser keeps exact running
moments, and each network is gradient-clipped on its own (a critic's loss scale leaves its
actor's update unchanged)."""

from __future__ import annotations

import pytest
import torch

from hmarl_cbf.algos.ppo import ReturnNormalizer
from hmarl_cbf.config import load_config


def test_return_normalizer_keeps_the_moments_of_everything_it_saw():
    gen = torch.Generator().manual_seed(0)
    batches = [300.0 + 50.0 * torch.randn(n, generator=gen) for n in (7, 120, 1, 33)]
    norm = ReturnNormalizer()
    for b in batches:
        norm.update(b)
    seen = torch.cat(batches).double()
    assert float(norm.mean) == pytest.approx(float(seen.mean()), rel=1e-12)
    assert float(norm.var) == pytest.approx(float(seen.var(unbiased=False)), rel=1e-10)
    assert float(norm.count) == seen.numel()
    z = norm.normalize(seen.float())
    assert abs(float(z.mean())) < 1e-4 and float(z.std(unbiased=False)) == pytest.approx(1.0, abs=1e-4)
    torch.testing.assert_close(norm.denormalize(z), seen.float())
    off = ReturnNormalizer(enabled=False)
    off.update(seen)
    assert torch.equal(off.normalize(seen), seen) and float(off.count) == 0.0


def _updated(one_batch, value_coef: float, value_norm: bool):
    cfg = load_config(overrides=["env=lidar-target", "num_envs=2", "env_args.max_steps=8", "env_args.n_agents=3",
                                 "ppo.epochs=2", "ppo.minibatches=2", "ppo.max_grad_norm=0.01",
                                 f"ppo.value_coef={value_coef}", f"ppo.value_norm={str(value_norm).lower()}"])
    agent, batch, _ = one_batch(cfg)
    agent.update(batch, torch.Generator().manual_seed(1))
    return agent


@pytest.mark.parametrize("value_norm", [True, False])
def test_a_critics_loss_scale_does_not_change_its_actors_update(one_batch, value_norm):
    """With a tight ``max_grad_norm``, scaling the critics' loss by 10⁴ changes the critics but
    not the actors: their gradients are clipped separately."""
    a, b = _updated(one_batch, 0.5, value_norm), _updated(one_batch, 5000.0, value_norm)
    sa, sb = a.state_dict(), b.state_dict()
    for prefix in ("skill_actor.", "qp_actor."):
        for k in (k for k in sa if k.startswith(prefix)):
            assert torch.equal(sa[k], sb[k]), k
    assert any(not torch.equal(sa[k], sb[k]) for k in sa if k.startswith("high_critic."))
