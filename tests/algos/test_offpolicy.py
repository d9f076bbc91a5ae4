"""The off-policy variant: SMDP epochs and QMIX targets, monotonic mixing, SAC pieces, replay."""

from __future__ import annotations

import math

import pytest
import torch

from hmarl_cbf.algos.qmix import conditional_greedy, skill_epochs, smdp_q_targets
from hmarl_cbf.algos.replay import ReplayBuffer
from hmarl_cbf.algos.sac import alpha_loss, unit_log_prob
from hmarl_cbf.config import load_config
from hmarl_cbf.networks import MonotonicMixer
from hmarl_cbf.train import build


def test_skill_epochs_and_smdp_rewards_by_hand():
    # 2 agents, 5 steps; epochs where a live agent decides: t = 0, 2, 4 (t = 1: only a dead slot)
    decide = torch.tensor([[1, 1], [0, 1], [1, 0], [0, 0], [0, 1]], dtype=torch.bool).unsqueeze(1)
    alive = torch.tensor([[1, 1], [1, 0], [1, 1], [1, 1], [1, 1]], dtype=torch.bool).unsqueeze(1)
    r = torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0]).reshape(5, 1, 1)
    epoch, next_t, ret, k = skill_epochs(decide, alive, r, gamma=0.9)
    assert epoch[:, 0].tolist() == [True, False, True, False, True]
    assert [int(next_t[t, 0]) for t in (0, 2, 4)] == [2, 4, 5]
    assert [float(k[t, 0]) for t in (0, 2, 4)] == [2.0, 2.0, 1.0]
    assert torch.allclose(ret[[0, 2, 4], 0, 0], torch.tensor([1 + 0.9 * 2, 3 + 0.9 * 4, 5.0]))
    # two epochs per transition: t = 0 runs to t = 4 over rewards 1..4, t = 2 to the end
    epoch, next_t, ret, k = skill_epochs(decide, alive, r, gamma=0.9, n=2)
    assert [int(next_t[t, 0]) for t in (0, 2, 4)] == [4, 5, 5] and [float(k[t, 0]) for t in (0, 2)] == [4.0, 3.0]
    assert torch.allclose(ret[[0, 2], 0, 0], torch.tensor([1 + 0.9 * 2 + 0.81 * 3 + 0.729 * 4, 3 + 0.9 * 4 + 0.81 * 5]))


def test_smdp_q_target_discounts_by_gamma_to_the_k_and_stops_at_terminal_rows():
    ret = torch.tensor([[1.0], [1.0], [2.0]])
    k = torch.tensor([1.0, 3.0, 3.0])
    nq = torch.tensor([[10.0], [10.0], [10.0]])
    done = torch.tensor([[False], [False], [True]])
    y = smdp_q_targets(ret, k, nq, done, gamma=0.5)
    assert torch.allclose(y.squeeze(-1), torch.tensor([1 + 0.5 * 10, 1 + 0.125 * 10, 2.0]))


def test_conditional_greedy_keeps_the_skills_of_continuing_agents():
    q = torch.tensor([[[1.0, 5.0, 2.0], [3.0, 0.0, 9.0]]])
    avail = torch.tensor([[[True, False, True], [True, True, True]]])
    z = conditional_greedy(q, avail, decide=torch.tensor([[True, False]]), current=torch.tensor([[1, 1]]))
    assert z.tolist() == [[2, 1]]  # agent 0: best available (skill 1 is masked); agent 1 keeps skill 1


def test_qmix_mixer_is_monotonic_in_every_agent_utility():
    torch.manual_seed(0)
    mixer = MonotonicMixer(n_agents=4, state_dim=6, embed=8)
    q = torch.randn(256, 4, requires_grad=True)
    state = 3 * torch.randn(256, 6)
    mixer(q, state).sum().backward()
    assert (q.grad >= 0).all() and (q.grad > 0).any()


def tiny_offpolicy(env="lidar-target", **over):
    pairs = [f"env={env}", "algo=hmarl-cbf-offpolicy", "num_envs=2", "env_args.max_steps=8", "env_args.n_agents=3",
             "total_env_steps=16", "eval_every=1", "eval_episodes=2", "checkpoint_every=1", "offpolicy.warmup=4",
             "offpolicy.updates_high=2", "offpolicy.updates_low=2", "offpolicy.batch_high=8",
             "offpolicy.batch_low=16"]
    return load_config(overrides=pairs + [f"{k}={v}" for k, v in over.items()])


def _minibatch(agent, n=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    N, S = agent.n_agents, agent.n_skills
    Do = agent.q_net.net[0].in_features - S - 2
    Ds = agent.mixer.b1.in_features
    return {"obs": torch.randn(n, N, Do, generator=g), "state": torch.randn(n, Ds, generator=g),
            "z": torch.randint(S, (n, N), generator=g), "alive": torch.ones(n, N, dtype=torch.bool),
            "elapsed": torch.randint(5, (n, N), generator=g), "decide": torch.rand(n, N, generator=g) < 0.5,
            "next_elapsed": torch.randint(5, (n, N), generator=g),
            "members": torch.ones(n, 1, N, dtype=torch.bool), "ret": torch.randn(n, 1, generator=g),
            "k": torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0])[:n], "next_obs": torch.randn(n, N, Do, generator=g),
            "next_state": torch.randn(n, Ds, generator=g), "next_avail": torch.ones(n, N, S, dtype=torch.bool),
            "next_z": torch.randint(S, (n, N), generator=g), "next_decide": torch.rand(n, N, generator=g) < 0.5,
            "next_alive": torch.ones(n, N, dtype=torch.bool)}


def test_qmix_targets_ignore_agents_that_left_and_do_not_bootstrap_empty_teams():
    env, skills, layer, agent = build(tiny_offpolicy())
    mb = _minibatch(agent)
    y = agent.high_targets(mb)
    nq = agent.greedy_value(*(mb[f"next_{n}"] for n in ("obs", "state", "avail", "decide", "z", "elapsed", "alive")),
                            mb["members"], target=True)
    assert torch.allclose(y, mb["ret"] + (0.99 ** mb["k"]).unsqueeze(-1) * nq)  # γ^k with the run's gamma
    # agent 2 left during the segment: its next observation no longer matters
    mb["next_alive"][:, 2] = False
    y_left = agent.high_targets(mb)
    mb["next_obs"][:, 2] += 100.0
    assert torch.equal(agent.high_targets(mb), y_left)
    mb["next_obs"][:, 0] += 100.0  # a live agent's does
    assert not torch.allclose(agent.high_targets(mb), y_left)
    mb["next_alive"][:] = False  # everyone left: the target is the segment's reward
    assert torch.equal(agent.high_targets(mb), mb["ret"])


def test_epoch_transitions_of_a_collected_episode():
    from hmarl_cbf.rollout.collector import collect

    cfg = tiny_offpolicy(**{"env_args.max_steps": 20, "offpolicy.n_step_epochs": 1})
    env, skills, layer, agent = build(cfg)
    batch, stats = collect(env, skills, layer, agent, cfg, torch.Generator().manual_seed(0), keep_steps=True)
    st, high, low = batch["steps"], batch["high"], batch["low"]
    epoch = st["epoch"]
    assert high["obs"].shape[0] == int(epoch.sum()) == stats["train/epochs"] and not epoch.all()
    tb = epoch.nonzero()  # transitions are in (step, env) order
    e0 = tb[tb[:, 1] == 0, 0]  # env 0's epochs
    assert torch.equal(high["k"][tb[:, 1] == 0], torch.diff(torch.cat([e0, torch.tensor([20])])).float())
    # the utilities see who is choosing: a new skill starts at elapsed 0, a running one later
    assert (high["elapsed"][high["decide"]] == 0).all() and (high["elapsed"][~high["decide"]] > 0).all()
    # the next epoch's observation is the observation at that step
    assert torch.equal(high["next_obs"][0], st["obs"][int(e0[1]), 0])
    assert low["obs"].shape[0] == 20 * 2 * 3 and torch.equal(low["next_obs"][0], st["low_obs"][1, 0, 0])
    assert torch.allclose(st["r_rev"], 0.5 * st["seg_adv"] / 3 + 0.5 * st["r_l"])


def test_unit_log_prob_is_a_density_on_the_unit_interval():
    dist = torch.distributions.Normal(torch.tensor([0.7]), torch.tensor([1.3]))
    u = torch.linspace(1e-5, 1 - 1e-5, 200_001, dtype=torch.float64)
    raw = torch.log(u) - torch.log1p(-u)
    d64 = torch.distributions.Normal(dist.mean.double(), dist.stddev.double())
    density = unit_log_prob(d64, raw.unsqueeze(-1)).exp()
    assert math.isclose(float(torch.trapezoid(density, u)), 1.0, abs_tol=1e-3)


@pytest.mark.parametrize("logp, rises", [(25.0, True), (15.0, False)])
def test_sac_temperature_moves_toward_the_entropy_target(logp, rises):
    # target entropy −20: entropy −E[log π] = −25 is below it (α must rise), −15 above (α must fall)
    log_alpha = torch.nn.Parameter(torch.tensor(0.0))
    opt = torch.optim.SGD([log_alpha], lr=0.1)
    loss = alpha_loss(log_alpha, torch.full((64,), logp), target_entropy=-20.0)
    opt.zero_grad()
    loss.backward()
    opt.step()
    assert (float(log_alpha.detach()) > 0.0) == rises


def test_replay_buffer_wraps_and_round_trips_through_its_state():
    buf = ReplayBuffer(capacity=5)
    for i in range(3):  # 9 transitions into 5 slots: the last 5 remain
        buf.add({"x": torch.arange(3 * i, 3 * i + 3).float().unsqueeze(-1), "flag": torch.ones(3, dtype=torch.bool)})
    assert len(buf) == 5 and sorted(buf.data["x"].squeeze(-1).tolist()) == [4.0, 5.0, 6.0, 7.0, 8.0]
    other = ReplayBuffer(capacity=5)
    other.load_state_dict(buf.state_dict())
    a, b = buf.sample(16, torch.Generator().manual_seed(3)), other.sample(16, torch.Generator().manual_seed(3))
    assert torch.equal(a["x"], b["x"]) and a["flag"].dtype == torch.bool
    buf.add({"x": torch.tensor([[9.0]]), "flag": torch.tensor([True])})
    other.add({"x": torch.tensor([[9.0]]), "flag": torch.tensor([True])})
    assert torch.equal(buf.data["x"], other.data["x"])  # the ring position was restored too
    with pytest.raises(ValueError, match="capacity"):
        ReplayBuffer(capacity=4).load_state_dict(buf.state_dict())
    with pytest.raises(ValueError, match="differ"):
        buf.add({"y": torch.zeros(1, 1)})


def test_epsilon_greedy_only_picks_available_skills():
    env, skills, layer, agent = build(tiny_offpolicy())
    obs = torch.randn(64, 3, env.obs_dim)
    avail = torch.rand(64, 3, len(skills)) < 0.5
    avail[..., 0] = True
    agent.epsilon = 1.0
    z, _ = agent.select_skills(obs, avail, generator=torch.Generator().manual_seed(0))
    assert avail.gather(-1, z.unsqueeze(-1)).all() and len(z.unique()) > 1
    agent.set_progress(10**9)
    assert agent.epsilon == pytest.approx(agent.cfg.offpolicy.eps_end)


def test_group_mixers_see_only_their_members():
    env, skills, layer, agent = build(tiny_offpolicy(**{"grouping.enabled": "true", "grouping.group_size": 2}))
    mb = _minibatch(agent)
    members = torch.tensor([[1, 1, 0], [1, 1, 0], [0, 0, 1]], dtype=torch.bool)  # groups {0, 1} and {2}
    mb["members"] = members.expand(5, 3, 3)
    q = agent.q_tot(mb["obs"], mb["state"], mb["z"], mb["elapsed"], mb["decide"], mb["alive"], mb["members"])
    assert q.shape == (5, 3) and torch.allclose(q[:, 0], q[:, 1])  # one value per group
    mb["obs"][:, 2] += 10.0  # agent 2 is not in the first group
    q2 = agent.q_tot(mb["obs"], mb["state"], mb["z"], mb["elapsed"], mb["decide"], mb["alive"], mb["members"])
    assert torch.equal(q2[:, 0], q[:, 0]) and not torch.allclose(q2[:, 2], q[:, 2])
