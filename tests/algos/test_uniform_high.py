"""The uniform-high ablation: skills drawn uniformly among the available ones (log π = −log of
their number), in training and in evaluation; its update trains the low level and the
high-level critic, never the skill actor; its evaluation is reproducible from its seeds."""

from __future__ import annotations

import json

import torch
from conftest import moved

from hmarl_cbf.cli import main
from hmarl_cbf.config import load_config
from hmarl_cbf.rollout import LearnedSkillPolicy, run_episodes
from hmarl_cbf.train import build, train


def _cfg(**over):
    pairs = ["env=lidar-target", "algo=uniform-high", "num_envs=2", "env_args.max_steps=8", "env_args.n_agents=3",
             "total_env_steps=16", "eval_every=1", "eval_episodes=2", "checkpoint_every=1", "ppo.epochs=1",
             "ppo.minibatches=2"]
    return load_config(overrides=pairs + [f"{k}={v}" for k, v in over.items()])


def test_skills_are_uniform_over_the_available_ones():
    env, skills, layer, agent = build(_cfg())
    try:
        gen = torch.Generator().manual_seed(0)
        available = torch.ones(4000, 2, len(skills), dtype=torch.bool)
        available[:, 1, 0] = False  # agent 1 may not take skill 0
        for deterministic in (False, True):  # no most likely skill: greedy draws too
            z, logp = agent.select_skills(torch.zeros(4000, 2, env.obs_dim), available, deterministic, gen)
            counts = torch.stack([torch.bincount(z[:, i], minlength=len(skills)) for i in (0, 1)]).float()
            assert counts[1, 0] == 0
            for i, n in ((0, len(skills)), (1, len(skills) - 1)):
                share = counts[i][counts[i] > 0] / 4000
                assert share.numel() == n and torch.allclose(share, torch.full_like(share, 1 / n), atol=0.03)
                assert torch.allclose(logp[:, i], torch.full((4000,), -float(torch.log(torch.tensor(n)))))
    finally:
        env.close()


def test_its_update_trains_the_low_level_and_the_critic_not_the_skill_actor(one_batch):
    agent, batch, gen = one_batch(_cfg())
    before = {k: v.clone() for k, v in agent.state_dict().items()}
    agent.update(batch, gen)
    assert moved(before, agent.state_dict()) == {"skill_actor": False, "high_critic": True, "qp_actor": True,
                                                 "low_critic": True}


def test_its_evaluation_is_reproducible_from_its_seeds(tmp_path):
    """The skills of an evaluation come from the rollout's seeded generator: the same seeds give
    the same episodes, call after call; other seeds, other skills."""
    cfg = _cfg()
    run = tmp_path / "run"
    train(cfg, run, progress=False)
    out = tmp_path / "again.json"
    assert main(["eval", str(run), "--json", str(out)]) == 0
    final, again = (json.loads(p.read_text()) for p in (run / "eval.json", out))
    assert again["success_rate"] == final["success_rate"] and again["reward"] == final["reward"]
    env, skills, layer, agent = build(cfg)
    env.close()
    policy = LearnedSkillPolicy(agent)
    runs = [run_episodes(cfg.env, episodes=2, seed=s, env_args=cfg.env_args, policy_obj=policy,
                         keep_trajectories=True) for s in (5, 5, 6)]
    z = [r.trajectories["skills"] for r in runs]
    assert torch.equal(torch.as_tensor(z[0]), torch.as_tensor(z[1])) and not torch.equal(
        torch.as_tensor(z[0]), torch.as_tensor(z[2]))
