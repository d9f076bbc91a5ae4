"""Learning happens: on a tiny task the trained policy's success rises well above uniform
skills', on- and off-policy."""

from __future__ import annotations

from hmarl_cbf.config import load_config
from hmarl_cbf.rollout import run_episodes
from hmarl_cbf.train import train

#: One agent, no obstacles, a 0.6 m arena, 64-step episodes.
TINY_TASK = {"n_agents": 1, "n_obstacles": 0, "area_size": 0.6, "max_steps": 64}


def test_on_policy_hmarl_cbf_learns_a_tiny_reaching_task(tmp_path):
    """Uniform skills end 9 % of the 64 evaluation episodes at the goal (measured: 0.094);
    80k env steps of on-policy training (about a minute on 2 cores) reach 0.42 on the same
    episodes (seed 0; 0.39–0.63 over its five evaluations). The test asks for 0.3, over three
    times the uniform level, and for the uniform level to stay below 0.2."""
    pairs = [f"env_args.{k}={v}" for k, v in TINY_TASK.items()] + [
        "env=lidar-target", "num_envs=32", "total_env_steps=81920", "eval_every=8", "eval_episodes=64", "seed=0",
        "ppo.lr_high=1e-3", "ppo.lr_low=1e-3"]
    cfg = load_config(overrides=pairs)
    learned = train(cfg, tmp_path / "run", progress=False)
    uniform = run_episodes("lidar-target", policy="uniform", episodes=64, seed=cfg.eval_seed, env_args=TINY_TASK,
                           batch=64).metrics
    assert uniform["success_rate"] < 0.2
    assert learned["success_rate"] >= 0.3, (learned["success_rate"], uniform["success_rate"])


def test_off_policy_hmarl_cbf_learns_the_same_tiny_task(tmp_path):
    """The off-policy variant (QMIX high level, SAC low level) on the same task and evaluation
    episodes: 41k env steps (16 envs, ε-greedy skills decayed over 20k steps, every learning
    rate 1e-3, one thread; about 3.5 min on one core) reach 0.34 (seed 0; measured). The test
    asks for 0.2, twice the uniform level of 0.094 (asserted below 0.2 by the test above)."""
    pairs = [f"env_args.{k}={v}" for k, v in TINY_TASK.items()] + [
        "env=lidar-target", "algo=hmarl-cbf-offpolicy", "num_envs=16", "total_env_steps=40960", "eval_every=0",
        "eval_episodes=64", "seed=0", "threads=1", "offpolicy.eps_decay_steps=20000", "offpolicy.lr_q=1e-3",
        "offpolicy.lr_actor=1e-3", "offpolicy.lr_critic=1e-3"]
    learned = train(load_config(overrides=pairs), tmp_path / "run", progress=False)
    assert learned["success_rate"] >= 0.2, learned["success_rate"]
