"""What a run directory reports, checked against the run itself: ``hmarl eval`` reproduces
the final ``eval.json``, ``best.pt`` holds the best of the evaluations in ``progress.csv``,
``--checkpoint last`` is the newest checkpoint, and a PPO update changes what it trains."""

from __future__ import annotations

import csv
import json

import torch

from hmarl_cbf.algos.ppo import clipped_policy_loss, normalize, value_loss
from hmarl_cbf.cli import main
from hmarl_cbf.config import load_config
from hmarl_cbf.rollout.collector import collect
from hmarl_cbf.train import build, latest_checkpoint, train


def tiny(**over):
    pairs = ["env=lidar-target", "num_envs=2", "env_args.max_steps=8", "env_args.n_agents=3", "total_env_steps=16",
             "eval_every=1", "eval_episodes=2", "checkpoint_every=1", "ppo.epochs=1", "ppo.minibatches=2"]
    return load_config(overrides=pairs + [f"{k}={v}" for k, v in over.items()])


def test_eval_of_a_finished_one_iteration_run_reproduces_its_eval_json(tmp_path):
    """One iteration: its only evaluation is the best, and the final agent is that agent, so
    ``hmarl eval RUN`` (best checkpoint, the run's evaluation seeds and episode count) must
    give the final ``eval.json``'s metrics to the last digit."""
    run = tmp_path / "run"
    train(tiny(), run, progress=False)
    final = json.loads((run / "eval.json").read_text())
    out = tmp_path / "again.json"
    assert main(["eval", str(run), "--json", str(out)]) == 0
    again = json.loads(out.read_text())
    def timing(k):  # wall-clock times (the QP's solve time, steps per second) differ run to run
        return k.endswith(("_ms", "sps"))

    def measured(d):
        return {k: measured(v) for k, v in d.items() if not timing(k)} if isinstance(d, dict) else d

    reported = [k for k in final if k not in ("run", "config")]  # metrics, their std, per episode
    assert "success_rate" in reported and "per_episode" in reported
    for k in reported:
        if not timing(k):
            assert measured(again[k]) == measured(final[k]), k


def test_best_checkpoint_holds_the_best_evaluation_of_the_run(tmp_path):
    """Four iterations, each evaluated: ``best.pt``'s reward is the largest ``eval/reward`` of
    ``progress.csv``, from the iteration that logged it, and its networks are that iteration's."""
    run = tmp_path / "run"
    train(tiny(total_env_steps=64, keep_checkpoints=10), run, progress=False)
    with (run / "progress.csv").open() as f:
        rewards = [float(r["eval/reward"]) for r in csv.DictReader(f)]
    assert len(rewards) == 4 and len(set(rewards)) > 1  # the evaluations differ: "best" means something
    best = torch.load(run / "checkpoints" / "best.pt", weights_only=False)
    first_best = rewards.index(max(rewards))
    assert best["best_reward"] == max(rewards)
    assert best["iteration"] == first_best + 1
    same = torch.load(run / "checkpoints" / f"iter_{first_best + 1:06d}.pt", weights_only=False)
    for k, v in best["agent"].items():
        assert torch.equal(v, same["agent"][k]), k


def test_eval_of_the_last_checkpoint_and_its_errors(tmp_path, capsys):
    """``--checkpoint last`` evaluates the newest ``iter_*.pt`` (recorded in the JSON); a run
    directory without checkpoints, or without a config, is one clear line and exit code 2."""
    run = tmp_path / "run"
    train(tiny(total_env_steps=32), run, progress=False)
    out = tmp_path / "last.json"
    assert main(["eval", str(run), "--checkpoint", "last", "--json", str(out)]) == 0
    assert json.loads(out.read_text())["checkpoint"] == str(latest_checkpoint(run))
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "config.yaml").write_text((run / "config.yaml").read_text())
    capsys.readouterr()
    assert main(["eval", str(empty)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no checkpoint" in err[0]
    assert main(["eval", str(tmp_path / "nowhere")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nowhere" in err[0]


def _losses(agent, batch, c):
    """Each level's full-batch PPO loss (the update's own objective, entropy included) on ``batch``."""
    out = {}
    with torch.no_grad():
        hl_adv, ll_adv = normalize(batch["hl_adv"]), normalize(batch["ll_adv"])
        dist = agent.skill_actor.dist(batch["hl_obs"], batch["hl_available"])
        pi, _ = clipped_policy_loss(dist.log_prob(batch["hl_action"]), batch["hl_logp"], hl_adv, c.clip)
        v = value_loss(agent.high_critic(batch["hl_critic_in"]), batch["hl_ret"])
        out["high"] = float(pi + c.value_coef * v - c.entropy_high * dist.entropy().mean())
        dist = agent.qp_actor.dist(batch["ll_obs"])
        pi, _ = clipped_policy_loss(dist.log_prob(batch["ll_action"]).sum(-1), batch["ll_logp"], ll_adv, c.clip)
        v = value_loss(agent.low_critic(batch["ll_obs"]), batch["ll_ret"])
        out["low"] = float(pi + c.value_coef * v - c.entropy_low * dist.entropy().sum(-1).mean())
    return out


def test_one_ppo_update_moves_every_network_and_lowers_its_loss_on_the_batch():
    """On one collected batch, four full-batch epochs: every trained network's parameters
    change, and each level's loss on that same batch goes down."""
    cfg = tiny(**{"ppo.epochs": 4, "ppo.minibatches": 1})
    env, skills, layer, agent = build(cfg)
    try:
        gen = torch.Generator().manual_seed(0)
        env.reset(seed=0)
        batch, _ = collect(env, skills, layer, agent, cfg, gen)
    finally:
        env.close()
    before = {k: v.clone() for k, v in agent.state_dict().items()}
    loss0 = _losses(agent, batch, cfg.ppo)
    agent.update(batch, gen)
    loss1 = _losses(agent, batch, cfg.ppo)
    for net in ("skill_actor", "qp_actor", "high_critic", "low_critic"):
        keys = [k for k in before if k.startswith(net + ".")]
        assert keys and any(not torch.equal(before[k], agent.state_dict()[k]) for k in keys), net
    assert loss1["high"] < loss0["high"] and loss1["low"] < loss0["low"], (loss0, loss1)
