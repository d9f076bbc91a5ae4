"""What a run directory reports, checked against the run itself: ``hmarl eval`` reproduces
the final ``eval.json``, ``best.pt`` holds the best of the evaluations in ``progress.csv``,
``--checkpoint last`` is the newest checkpoint, and a PPO update changes what it trains."""

from __future__ import annotations

import csv
import json

import pytest
import torch
from conftest import moved

from hmarl_cbf.algos.ppo import clipped_policy_loss, normalize, value_loss
from hmarl_cbf.cli import main
from hmarl_cbf.config import load_config
from hmarl_cbf.train import latest_checkpoint, train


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
        v = value_loss(agent.high_critic(batch["hl_critic_in"]), agent.high_value_norm.normalize(batch["hl_ret"]))
        out["high"] = float(pi + c.value_coef * v - c.entropy_high * dist.entropy().mean())
        dist = agent.qp_actor.dist(batch["ll_obs"])
        pi, _ = clipped_policy_loss(dist.log_prob(batch["ll_action"]).sum(-1), batch["ll_logp"], ll_adv, c.clip)
        v = value_loss(agent.low_critic(batch["ll_obs"]), agent.low_value_norm.normalize(batch["ll_ret"]))
        out["low"] = float(pi + c.value_coef * v - c.entropy_low * dist.entropy().sum(-1).mean())
    return out


def test_one_ppo_update_moves_every_network_and_lowers_its_loss_on_the_batch(one_batch):
    """On one collected batch, four full-batch epochs: every trained network's parameters
    change, and each level's loss on that same batch goes down."""
    cfg = tiny(**{"ppo.epochs": 4, "ppo.minibatches": 1})
    agent, batch, gen = one_batch(cfg)
    before = {k: v.clone() for k, v in agent.state_dict().items()}
    # the critics' targets in the units the update will use (merging the same batch's returns
    # again in update() leaves exact moments unchanged)
    agent.high_value_norm.update(batch["hl_ret"])
    agent.low_value_norm.update(batch["ll_ret"])
    loss0 = _losses(agent, batch, cfg.ppo)
    agent.update(batch, gen)
    loss1 = _losses(agent, batch, cfg.ppo)
    assert all(moved(before, agent.state_dict()).values())
    assert loss1["high"] < loss0["high"] and loss1["low"] < loss0["low"], (loss0, loss1)


def _fake_run(path, env, algo, seed, metrics, curve):
    """A finished run directory written by hand: ``eval.json`` with ``metrics``, ``progress.csv``
    with the evaluations ``curve`` = ``[(env_steps, success_rate)]``."""
    path.mkdir(parents=True)
    (path / "eval.json").write_text(json.dumps({**metrics, "config": {"env": env}, "run": {
        "config": {"env": env, "algo": algo, "seed": seed, "grouping": {"enabled": False}}, "env_steps": 400}}))
    with (path / "progress.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["env_steps", "eval/success_rate", "eval/reward"])
        for step, success in curve:
            w.writerow([step, success, 0.0])
    return str(path)


def test_a_report_cell_is_the_mean_and_std_of_its_runs(tmp_path):
    """Three seeds of one configuration with success 0.8, 0.9, 1.0: mean 0.900, population std
    sqrt((0.01 + 0 + 0.01) / 3) = 0.0816 -> "0.900 ± 0.082". Rewards −1, −2, −3: "-2.000 ±
    0.816". Steps to final success: curves (100: 0.2, 200: 0.9, 300: 0.95, 400: 0.9) reach
    0.95 × 0.9 = 0.855 first at 200; (100: 0.5, 200: 1.0) at 200; (100: 0.8, 200: 0.8, 300: 0.8)
    at 100 -> mean 166.667, std 47.140."""
    curves = [[(100, 0.2), (200, 0.9), (300, 0.95), (400, 0.9)], [(100, 0.5), (200, 1.0)],
              [(100, 0.8), (200, 0.8), (300, 0.8)]]
    base = {"safety_rate": 1.0, "safety_rate_exact": 1.0, "min_barrier": 0.1, "qp_infeasible_rate": 0.0}
    runs = [_fake_run(tmp_path / f"s{k}", "lidar-target", "hmarl-cbf", k,
                      {**base, "success_rate": s, "reward": r}, curves[k])
            for k, (s, r) in enumerate(((0.8, -1.0), (0.9, -2.0), (1.0, -3.0)))]
    assert main(["report", *runs, "--out", str(tmp_path / "rep")]) == 0
    head, _, row = (tmp_path / "rep" / "table.md").read_text().strip().splitlines()
    cells = dict(zip([c.strip() for c in head.strip("|").split("|")], [c.strip() for c in row.strip("|").split("|")],
                     strict=True))
    assert cells["seeds"] == "3"
    assert cells["success_rate"] == "0.900 ± 0.082"
    assert cells["reward"] == "-2.000 ± 0.816"
    assert cells["steps_to_final_success"] == "166.667 ± 47.140"
    assert cells["safety_rate"] == "1.000 ± 0.000"


def test_the_shipped_configs_load_and_bad_files_get_one_clear_line(tmp_path, capsys):
    """Every YAML under hmarl_cbf/configs loads into a validated config with the values it
    writes; a malformed file and a wrong type each fail with one line naming the problem, and
    ``hmarl train`` exits with code 2 on them."""
    from pathlib import Path

    import yaml

    from hmarl_cbf.config import ConfigError

    shipped = sorted((Path(__file__).parents[1] / "hmarl_cbf" / "configs").glob("*.yaml"))
    assert shipped
    for path in shipped:
        cfg = load_config(path)
        for key, value in yaml.safe_load(path.read_text()).items():
            if not isinstance(value, dict):
                assert getattr(cfg, key) == value, (path.name, key)
    # numbers in exponent notation, which YAML 1.1 reads as strings, are numbers
    cfg = load_config(overrides=["ppo.lr_high=1e-3", "total_env_steps=3e5"])
    assert cfg.ppo.lr_high == 0.001 and cfg.total_env_steps == 300000
    exp = tmp_path / "exp.yaml"
    exp.write_text("ppo: {lr_low: 3e-4}\n")
    assert load_config(exp).ppo.lr_low == 0.0003
    bad, typed = tmp_path / "bad.yaml", tmp_path / "typed.yaml"
    bad.write_text("env: lidar-target\nnum_envs: [2\n")
    typed.write_text("num_envs: many\n")
    for path, says in ((bad, r"not valid YAML at line 3"), (typed, r"'num_envs' must be an integer")):
        with pytest.raises(ConfigError, match=says) as err:
            load_config(path)
        assert "\n" not in str(err.value) and str(path) in str(err.value)
    for path in (bad, typed):
        capsys.readouterr()
        assert main(["train", "--config", str(path), "--run-dir", str(tmp_path / "r")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and str(path) in err[0], err
