"""``low_level_gradient = through_qp``: the control Gaussian around the QP's solution, its
gradient through the QP's KKT backward, certified exploration, and the config's errors."""

from __future__ import annotations

import pytest
import torch

from hmarl_cbf.algos import through_qp
from hmarl_cbf.config import ConfigError, load_config
from hmarl_cbf.rollout.collector import collect
from hmarl_cbf.train import build, train


def _cfg(env="lidar-target", **over):
    pairs = [f"env={env}", "num_envs=2", "env_args.max_steps=12", "env_args.n_agents=3", "total_env_steps=24",
             "eval_every=1", "eval_episodes=2", "checkpoint_every=1", "ppo.epochs=1", "ppo.minibatches=2",
             "low_level_gradient=through_qp"]
    return load_config(overrides=pairs + [f"{k}={v}" for k, v in over.items()])


def _double(inputs):
    return inputs.map(lambda t: t.double() if t.is_floating_point() else t)


def _directional_derivatives(f, weight, eps: float = 1e-6):
    """``(∇f, ∇f · v, central difference of f along v)`` for a random direction ``v`` of ``weight``."""
    (grad,) = torch.autograd.grad(f(), weight)
    direction = torch.randn(weight.shape, generator=torch.Generator().manual_seed(3), dtype=weight.dtype)
    with torch.no_grad():
        weight.add_(eps * direction)
        up = f()
        weight.sub_(2 * eps * direction)
        down = f()
        weight.add_(eps * direction)
    return grad, (grad * direction).sum(), (up - down) / (2 * eps)


@pytest.mark.parametrize("env", ["lidar-target", "lidar-bicycle-target"])
def test_log_prob_gradient_through_the_qp_matches_finite_differences(env):
    """d log N(a; u*(φ(o)), σ²) / dθ for the network's last layer, by autograd through the QP's
    KKT backward against central differences of the whole composition (float64)."""
    cfg = _cfg(env)
    e, skills, layer, agent = build(cfg)
    batch, _ = collect(e, skills, layer, agent, cfg, torch.Generator().manual_seed(1))
    agent.double()
    pick = torch.arange(0, batch["ll_obs"].shape[0], 7)[:12]
    obs, a = batch["ll_obs"][pick].double(), batch["ll_action"][pick].double()
    inputs = _double(batch["ll_inputs"].map(lambda t: t[pick]))
    weight = agent.qp_actor.net[-1].weight
    with torch.no_grad():  # move the parameters off their (symmetric) start so every entry of φ matters
        weight.add_(0.3 * torch.randn(weight.shape, generator=torch.Generator().manual_seed(2), dtype=weight.dtype))

    def f():
        phi = agent.qp_parameters_mean(obs).unsqueeze(1)
        return through_qp.log_prob(layer, inputs, phi, a.unsqueeze(1), agent.control_log_std).sum()

    grad, analytic, fd = _directional_derivatives(f, weight)
    assert grad.abs().max() > 1e-3  # the QP passes a gradient to the network
    assert torch.isclose(analytic, fd, rtol=1e-4, atol=1e-6), (float(analytic), float(fd))


def test_exploration_is_certified_and_centred_on_the_qp_solution():
    """With a huge control noise, every executed control still satisfies every CBF row where the
    certification QP is feasible; the log-probability is the Gaussian's around ``u*``."""
    cfg = _cfg()
    e, skills, layer, agent = build(cfg)
    e.reset()
    obs = e.observation()
    z, _ = agent.select_skills(obs, skills.availability(e))
    skills.start(e, z, torch.ones_like(z, dtype=torch.bool))
    inputs = e.safety_inputs(skills.clf_targets())
    phi = agent.qp_parameters_mean(agent.low_obs(obs, skills)).detach()
    log_std = torch.full((2,), 2.0)
    u, info, a, logp = through_qp.explore(layer, inputs, phi, log_std, torch.Generator().manual_seed(0))
    u_star, _ = layer(inputs, phi)
    std = through_qp.control_std(layer, inputs, log_std)
    assert (a - u_star).abs().max() > 1.0  # the noise is large
    expected = torch.distributions.Normal(u_star, std).log_prob(a).sum(-1)
    assert torch.allclose(logp, expected.to(logp), atol=1e-5)
    G, h, _ = layer.constraint_rows(inputs, layer.spec.split(phi))
    ok = ~info.infeasible & ~info.fallback
    slack = (G @ u.unsqueeze(-1)).squeeze(-1) - h
    assert ok.any() and (slack[ok] <= 1e-5).all()
    lb, ub = layer.control_box(inputs)
    assert ((u >= lb - 1e-6) & (u <= ub + 1e-6)).all()


def test_through_qp_trains_and_its_run_evaluates(tmp_path):
    metrics = train(_cfg(), tmp_path / "run", progress=False)
    assert 0.0 <= metrics["safety_rate_exact"] <= 1.0
    header = (tmp_path / "run" / "progress.csv").read_text().splitlines()[0]
    assert "losses/low_policy_loss" in header
    state = torch.load(sorted((tmp_path / "run" / "checkpoints").glob("iter_*.pt"))[-1], weights_only=True)
    assert "control_log_std" in state["agent"]


def test_offpolicy_actor_gradient_through_the_qp_matches_finite_differences():
    """SAC's actor loss ``α log π − min Q(o, u*(φ))`` with the critics on the certified control:
    autograd through the QP against central differences (float64, the same noise)."""
    cfg = _cfg(algo="hmarl-cbf-offpolicy", **{"offpolicy.warmup": 10**6})
    e, skills, layer, agent = build(cfg)
    batch, _ = collect(e, skills, layer, agent, cfg, torch.Generator().manual_seed(1))
    low = batch["low"]
    assert low["control"].shape == (low["obs"].shape[0], 2) and low["control"].abs().max() <= 1.0 + 1e-6
    assert any(k.startswith("next_qp:") for k in low)
    agent.double()
    mb = {k: (v[:16].double() if v.is_floating_point() else v[:16]) for k, v in low.items()}
    weight = agent.qp_actor.net[-1].weight

    def f():
        return agent.actor_losses(mb, torch.Generator().manual_seed(5))[0]

    grad, analytic, fd = _directional_derivatives(f, weight)
    assert grad.abs().max() > 1e-6
    assert torch.isclose(analytic, fd, rtol=1e-4, atol=1e-8), (float(analytic), float(fd))


def test_offpolicy_through_qp_trains(tmp_path):
    metrics = train(_cfg(algo="hmarl-cbf-offpolicy", **{"offpolicy.warmup": 4, "offpolicy.updates_low": 2,
                                                        "offpolicy.batch_low": 16}), tmp_path / "run", progress=False)
    assert 0.0 <= metrics["safety_rate_exact"] <= 1.0
    header = (tmp_path / "run" / "progress.csv").read_text().splitlines()[0]
    assert "losses/low_critic_loss" in header


def test_low_level_gradient_error_names_the_fix():
    with pytest.raises(ConfigError, match="did you mean 'through_qp'"):
        load_config(overrides=["low_level_gradient=through-qp"])


@pytest.mark.parametrize("algo", ["hmarl-cbf", "hmarl-cbf-offpolicy"])
def test_through_qp_trains_on_metadrive(algo, tmp_path):
    """The real simulator's QP (road, lane-end and vehicle barriers, per-vehicle control boxes)
    through both variants' updates."""
    over = {"num_envs": 1, "env_args.max_steps": 10, "total_env_steps": 10, "eval_episodes": 1,
            "offpolicy.warmup": 4, "offpolicy.updates_low": 2, "offpolicy.batch_low": 16, "algo": algo}
    metrics = train(_cfg("metadrive-merging", **over), tmp_path / "run", progress=False)
    assert 0.0 <= metrics["safety_rate_exact"] <= 1.0
    header = (tmp_path / "run" / "progress.csv").read_text().splitlines()[0]
    assert "losses/low_" in header
