"""Training runs with tiny configs: every env, resume determinism, eval from a run dir, errors."""

from __future__ import annotations

import json

import pytest
import torch

from hmarl_cbf.algos import ALGORITHMS
from hmarl_cbf.cli import main
from hmarl_cbf.config import ConfigError, load_config
from hmarl_cbf.envs import env_names
from hmarl_cbf.rollout.collector import collect
from hmarl_cbf.train import build, train


def tiny(env="lidar-target", **over):
    pairs = [f"env={env}", "num_envs=2", "env_args.max_steps=8", "env_args.n_agents=3", "total_env_steps=16",
             "eval_every=1", "eval_episodes=2", "checkpoint_every=1", "ppo.epochs=1", "ppo.minibatches=2",
             "offpolicy.warmup=4", "offpolicy.updates_high=2", "offpolicy.updates_low=2", "offpolicy.batch_high=8",
             "offpolicy.batch_low=16"]
    pairs += [f"{k}={v}" for k, v in over.items()]
    return load_config(overrides=pairs)


def _env_algo_pairs():
    """Every registered env with an algorithm: each LiDAR env with every algorithm; the
    MetaDrive scenarios (a minute or two each) take the algorithms in turn, so that every
    algorithm trains on both suites and every scenario trains once."""
    algos = sorted(ALGORITHMS)
    pairs = [(name, algo) for name in env_names() if not name.startswith("metadrive-") for algo in algos]
    driving = [name for name in env_names() if name.startswith("metadrive-")]
    return pairs + [(name, algos[k % len(algos)]) for k, name in enumerate(driving)]


@pytest.mark.parametrize("name,algo", _env_algo_pairs())
def test_every_registered_env_trains_one_iteration(name, algo, tmp_path):
    metrics = train(tiny(name, algo=algo), tmp_path / "run", progress=False)
    assert 0.0 <= metrics["safety_rate_exact"] <= 1.0 and "reward" in metrics
    assert (tmp_path / "run" / "progress.csv").exists() and (tmp_path / "run" / "eval.json").exists()
    rows = (tmp_path / "run" / "progress.csv").read_text()
    assert "losses/" in rows.splitlines()[0]  # both levels were updated


@pytest.mark.parametrize("algo", sorted(ALGORITHMS))
def test_collection_respects_masks_and_does_not_redecide_running_skills(algo):
    cfg = tiny(algo=algo, **{"env_args.max_steps": 20})
    env, skills, layer, agent = build(cfg)
    batch, stats = collect(env, skills, layer, agent, cfg, torch.Generator().manual_seed(0), keep_steps=True)
    st = batch["steps"]
    z, d = st["z"], st["decide"]
    assert d[0].all() and not d.all()  # some skills run for several steps
    changed = z[1:] != z[:-1]
    assert not (changed & ~d[1:]).any()  # a skill changes only where its agent decided
    assert int(d.sum()) == stats["train/decisions"]
    assert st["avail"].gather(-1, z.unsqueeze(-1)).squeeze(-1)[d].all()  # never picks an unavailable skill
    if algo == "hmarl-cbf":
        assert batch["hl_action"].shape[0] == int(d.sum())
        assert batch["ll_obs"].shape[0] == 20 * 2 * 3
    assert torch.allclose(st["r_rev"], 0.5 * st["seg_adv"] / 3 + 0.5 * st["r_l"])


def _params(run_dir):
    ck = sorted((run_dir / "checkpoints").glob("iter_*.pt"))[-1]
    return torch.load(ck, weights_only=False)["agent"]


@pytest.mark.parametrize("algo,gradient", [(a, g) for a in sorted(ALGORITHMS) for g in ("score", "through_qp")])
def test_resume_gives_the_same_next_update(algo, gradient, tmp_path):
    cfg = tiny(algo=algo, total_env_steps=32, low_level_gradient=gradient)  # 2 iterations
    train(cfg, tmp_path / "full", progress=False)
    half = tiny(algo=algo, total_env_steps=16, low_level_gradient=gradient)
    train(half, tmp_path / "split", progress=False)
    # extend the stopped run's budget and resume it from its last checkpoint
    text = (tmp_path / "split" / "config.yaml").read_text().replace("total_env_steps: 16", "total_env_steps: 32")
    (tmp_path / "split" / "config.yaml").write_text(text)
    assert main(["train", "--resume", str(tmp_path / "split")]) == 0
    a, b = _params(tmp_path / "full"), _params(tmp_path / "split")
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    rows = (tmp_path / "split" / "progress.csv").read_text().strip().splitlines()
    assert len(rows) == 3  # header + 2 iterations
    if not ALGORITHMS[algo]["on_policy"]:  # the replay buffers were restored, not refilled
        sa, sb = (torch.load(sorted((r / "checkpoints").glob("state_iter_*.pt"))[-1], weights_only=False)
                  for r in (tmp_path / "full", tmp_path / "split"))
        assert sa["replay_low"]["size"] == sb["replay_low"]["size"] == 2 * 2 * 8 * 3
        for k, v in sa["replay_high"]["data"].items():
            assert torch.equal(v, sb["replay_high"]["data"][k]), k


def test_eval_needs_only_the_run_dir_and_rejects_foreign_checkpoints(tmp_path):
    run = tmp_path / "run"
    train(tiny(), run, progress=False)
    out = tmp_path / "eval.json"
    assert main(["eval", str(run), "--json", str(out), "--episodes", "2"]) == 0
    data = json.loads(out.read_text())
    for key in ("success_rate", "safety_rate", "safety_rate_exact", "reward", "min_barrier", "qp_infeasible_rate"):
        assert key in data
    # held-out episodes: another seed gives other episodes, and the JSON records the seeds
    held = tmp_path / "held.json"
    assert main(["eval", str(run), "--json", str(held), "--episodes", "2", "--seed", "777"]) == 0
    other = json.loads(held.read_text())
    assert other["config"]["seed"] == 777 and other["config"]["batch_seeds"] == [777]
    assert data["config"]["seed"] == tiny().eval_seed
    assert other["per_episode"]["reward"] != data["per_episode"]["reward"]
    # a checkpoint of lidar-target loaded for lidar-spread is refused with a clear message
    text = (run / "config.yaml").read_text().replace("env: lidar-target", "env: lidar-spread")
    (run / "config.yaml").write_text(text)
    assert main(["eval", str(run)]) == 2
    with pytest.raises(ValueError, match="trained on 'lidar-target'"):
        from hmarl_cbf.evaluate import evaluate_run

        evaluate_run(run)


class _NotPlainData:
    """Any pickled object: unpickling it could run code (its class's ``__reduce__``)."""


def test_a_checkpoint_with_pickled_objects_is_refused_with_one_line(tmp_path):
    """Checkpoints load with torch's safe loader: a run directory from someone else whose
    checkpoint holds a pickled object (not tensors, numbers, strings or containers of them) is
    refused with one clear line, by the API and by ``hmarl eval``; our own load as before."""
    run = tmp_path / "run"
    train(tiny(), run, progress=False)
    assert main(["eval", str(run), "--episodes", "1"]) == 0
    ck = sorted((run / "checkpoints").glob("iter_*.pt"))[-1]
    payload = torch.load(ck, weights_only=True)
    torch.save({**payload, "note": _NotPlainData()}, ck)
    from hmarl_cbf.evaluate import evaluate_run

    with pytest.raises(ValueError, match="refused, it holds pickled objects other than plain data") as err:
        evaluate_run(run, checkpoint="last")
    assert "\n" not in str(err.value)
    assert main(["eval", str(run), "--checkpoint", "last"]) == 2


def test_report_writes_tables_and_plots(tmp_path):
    runs = []
    for seed in (0, 1):
        train(tiny(seed=seed), tmp_path / f"s{seed}", progress=False)
        runs.append(str(tmp_path / f"s{seed}"))
    train(tiny(algo="hmarl-cbf-offpolicy"), tmp_path / "off", progress=False)
    runs.append(str(tmp_path / "off"))
    assert main(["report", *runs, "--out", str(tmp_path / "rep"), "--uniform", "--doc", str(tmp_path / "r.md")]) == 0
    md = (tmp_path / "rep" / "table.md").read_text()
    assert "lidar-target" in md and "±" in md and "| 2 |" in md
    rows = md.strip().splitlines()
    assert "steps_to_final_success" in rows[0]
    assert sum("| hmarl-cbf |" in r for r in rows) == 1 and sum("| hmarl-cbf-offpolicy |" in r for r in rows) == 1
    assert sum("uniform skills" in r for r in rows) == 1  # one baseline per env
    assert "\\pm" in (tmp_path / "rep" / "table.tex").read_text()
    assert (tmp_path / "rep" / "curves.png").stat().st_size > 1000
    doc = (tmp_path / "r.md").read_text()
    assert "uniform skills" in doc and "hmarl report" in doc and "curves.png" in doc


def test_report_of_a_driving_run_uses_the_driving_metrics(tmp_path):
    # with grouping: the group rewards come from MetaDrive's per-vehicle rewards of the step
    train(tiny("metadrive-merging", num_envs=1, **{"grouping.enabled": "true"}), tmp_path / "md", progress=False)
    assert main(["report", str(tmp_path / "md"), "--out", str(tmp_path / "rep")]) == 0
    md = (tmp_path / "rep" / "table.md").read_text()
    assert "metadrive-merging" in md and "crash_rate" in md and "success_weighted_time" in md
    assert "safety_rate |" not in md  # the lidar-cost metric does not exist for MetaDrive
    out = tmp_path / "md_eval.json"
    assert main(["eval", str(tmp_path / "md"), "--episodes", "1", "--json", str(out)]) == 0
    assert "crash_rate" in json.loads(out.read_text())


def test_config_errors_are_one_line_and_runs_are_not_overwritten(tmp_path):
    with pytest.raises(ConfigError, match="unknown config key 'ppo.lr_hgh'; did you mean 'ppo.lr_high'"):
        load_config(overrides=["ppo.lr_hgh=1e-3"])
    with pytest.raises(ConfigError, match="must be an integer"):
        load_config(overrides=["num_envs=many"])
    with pytest.raises(ConfigError, match="revised_lambda"):
        load_config(overrides=["reward.revised_lambda=2"])
    train(tiny(), tmp_path / "run", progress=False)
    assert main(["train", "--run-dir", str(tmp_path / "run"), "num_envs=2", "total_env_steps=16",
                 "env_args.max_steps=8"]) == 2
    assert main(["train", "--resume", str(tmp_path / "nothing")]) == 2


def test_spatial_groups_and_group_rewards():
    from hmarl_cbf.envs import make_env
    from hmarl_cbf.rollout.collector import spatial_groups

    pos = torch.tensor([[[1.0, 0.5], [0.5, 1.0], [0.0, 0.5], [0.5, 0.0], [0.9, 0.9]]])  # angles 0, 90, 180, -90, 45
    m = spatial_groups(pos, 1.0, 2)
    # angular order: -90 (3), 0 (0), 45 (4), 90 (1), 180 (2) -> groups {3, 0}, {4, 1}, {2}
    assert m[0, 3, 0] and m[0, 4, 1] and not m[0, 0, 4] and m[0, 2].sum() == 1 and torch.equal(m, m.transpose(1, 2))
    env = make_env("lidar-target", num_envs=3, n_agents=5)
    u = torch.rand(3, 5, 2) * 2 - 1
    assert torch.allclose(env.agent_rewards(u).mean(-1), env.reward(u), atol=1e-7)


def test_grouping_trains_with_group_critics(tmp_path):
    cfg = tiny(**{"grouping.enabled": "true", "grouping.group_size": 2})
    from hmarl_cbf.rollout.collector import spatial_groups

    env, skills, layer, agent = build(cfg)
    assert agent.high_critic.net[0].in_features == 2 * env.obs_dim
    members = spatial_groups(env.states[..., :2], env.cfg.area_size, 2)  # the groups collect() will form
    batch, _ = collect(env, skills, layer, agent, cfg, torch.Generator().manual_seed(0), keep_steps=True)
    r = batch["steps"]["r_h"]  # [T, B, N]
    same = members & ~torch.eye(3, dtype=torch.bool)
    for b, i, k in same.nonzero().tolist():
        assert torch.equal(r[:, b, i], r[:, b, k])  # members of a group share its reward
    lone = members.sum(-1) == 1  # 3 agents in groups of 2: one agent per env is alone
    b, i = lone.nonzero()[0].tolist()
    assert not torch.allclose(r[:, b, i], r[:, b, (i + 1) % 3])
    assert train(cfg, tmp_path / "run", progress=False)["safety_rate_exact"] >= 0.0


def test_eval_with_another_agent_count_when_the_observation_size_is_fixed(tmp_path):
    from hmarl_cbf.evaluate import evaluate_run

    run = tmp_path / "run"
    train(tiny(**{"env_args.obs_neighbors": 2}), run, progress=False)
    res = evaluate_run(run, episodes=2, env_overrides={"n_agents": 6, "n_obstacles": 4})
    assert res.config["n_agents"] == 6 and 0.0 <= res.metrics["success_rate"] <= 1.0
    train(tiny(), tmp_path / "run2", progress=False)  # obs_neighbors = min(6, N - 1) grows with N
    with pytest.raises(ValueError, match="obs_neighbors"):
        evaluate_run(tmp_path / "run2", episodes=2, env_overrides={"n_agents": 6})


def test_seeds_followed_by_overrides_parse():
    from hmarl_cbf.cli import build_parser

    a = build_parser().parse_args(["train", "--seeds", "0", "1", "total_env_steps=10", "ppo.epochs=1"])
    assert a.seeds == [0, 1] and a.seed_overrides == ["total_env_steps=10", "ppo.epochs=1"]
    with pytest.raises(SystemExit):
        build_parser().parse_args(["train", "--seeds", "zero"])


def test_learning_rates_anneal_linearly_when_asked():
    env, skills, layer, agent = build(tiny(**{"ppo.anneal_lr": "true", "total_env_steps": 1000}))
    agent.set_progress(250)
    assert agent.opt_high.param_groups[0]["lr"] == pytest.approx(0.75 * agent.cfg.ppo.lr_high)
    assert agent.opt_low.param_groups[0]["lr"] == pytest.approx(0.75 * agent.cfg.ppo.lr_low)
    env, skills, layer, agent = build(tiny(total_env_steps=1000))
    agent.set_progress(250)
    assert agent.opt_high.param_groups[0]["lr"] == agent.cfg.ppo.lr_high


def test_steps_to_final_success_is_the_first_evaluation_near_the_final_rate():
    from hmarl_cbf.report.tables import steps_to_final_success

    curve = [{"env_steps": s, "eval/success_rate": v} for s, v in ((10, "0.2"), (20, ""), (30, "0.87"), (40, "0.95"),
                                                                   (50, "0.9"))]
    assert steps_to_final_success(curve) == 30  # 0.87 >= 0.95 * 0.9
    assert steps_to_final_success(curve[:1] + [{"env_steps": 60, "eval/success_rate": "0"}]) is None
    assert steps_to_final_success([]) is None
