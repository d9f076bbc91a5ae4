"""The LiDAR suite: every registered LiDAR env passes the same checks (ENVIRONMENTS.md §2)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from hmarl_cbf.envs import EnvArgumentError, env_names, make_env
from hmarl_cbf.envs.lidar.geometry import MISS_FRACTION, ray_angles, rectangle_corners, rectangle_distance

LIDAR_ENVS = env_names("lidar")


def test_the_suite_is_registered():
    assert {"lidar-target", "lidar-spread", "lidar-bicycle-target"} <= set(LIDAR_ENVS)


@pytest.mark.parametrize("name", LIDAR_ENVS)
@pytest.mark.parametrize("n_agents", [3, 8, 32])
def test_shapes(name, n_agents):
    env = make_env(name, num_envs=3, seed=0, n_agents=n_agents)
    obs = env.reset(seed=1)
    B, N = 3, n_agents
    assert obs.shape == (B, N, env.obs_dim) and torch.isfinite(obs).all()
    assert env.global_state().shape == (B, env.global_state_dim)
    u = torch.zeros(B, N, env.action_dim)
    res = env.step(u)
    assert res.obs.shape == (B, N, env.obs_dim)
    assert res.reward.shape == (B,) and res.cost.shape == (B, N, 2)
    assert res.done.shape == res.truncated.shape == (B,) and not res.done.any()
    assert env.cost_names == ("agent", "obstacle")


@pytest.mark.parametrize("name", LIDAR_ENVS)
def test_seeded_reset_is_deterministic_and_partial_reset_touches_only_masked_envs(name):
    a, b = make_env(name, num_envs=4, seed=0), make_env(name, num_envs=4, seed=0)
    for env in (a, b):
        env.reset(seed=7)
    assert torch.equal(a.states, b.states) and torch.equal(a.goals, b.goals) and torch.equal(a.centers, b.centers)
    c = make_env(name, num_envs=4, seed=0)
    c.reset(seed=8)
    assert not torch.equal(a.states, c.states)
    u = torch.rand(4, a.n_agents, 2) * 2 - 1
    a.step(u)
    b.step(u)
    assert torch.equal(a.states, b.states)
    before = a.states.clone()
    mask = torch.tensor([True, False, True, False])
    a.reset(env_mask=mask)
    b.reset(env_mask=mask)
    assert torch.equal(a.states, b.states)  # deterministic given the seed and call sequence
    assert torch.equal(a.states[~mask], before[~mask]) and not torch.equal(a.states[mask], before[mask])
    assert (a.t[mask] == 0).all() and (a.t[~mask] == 1).all()


@pytest.mark.parametrize("name", LIDAR_ENVS)
def test_episode_is_truncated_at_max_steps(name):
    env = make_env(name, num_envs=2, seed=0, max_steps=5)
    flags = [bool(env.step(torch.zeros(2, env.n_agents, 2)).truncated.all()) for _ in range(5)]
    assert flags == [False] * 4 + [True]


@pytest.mark.parametrize("name", LIDAR_ENVS)
def test_bad_arguments_get_one_line_errors(name):
    with pytest.raises(EnvArgumentError, match="unknown argument 'n_agent'; did you mean 'n_agents'"):
        make_env(name, n_agent=4)
    with pytest.raises(EnvArgumentError, match="n_agents must be >= 1"):
        make_env(name, n_agents=0)
    with pytest.raises(EnvArgumentError, match="not a valid int"):
        make_env(name, n_agents="many")
    env = make_env(name, n_agents="5", area_size="2.0")  # strings (--env-arg) are converted
    assert env.n_agents == 5 and env.cfg.area_size == 2.0
    with pytest.raises(ValueError, match="NaN"):
        env.step(torch.full((1, 5, 2), float("nan")))
    with pytest.raises(ValueError, match="shape"):
        env.step(torch.zeros(1, 4, 2))
    with pytest.raises(EnvArgumentError, match="could not place"):
        make_env(name, n_agents=32, area_size=0.3)


def test_unknown_env_name():
    with pytest.raises(EnvArgumentError, match="unknown environment 'lidar-targt'; did you mean 'lidar-target'"):
        make_env("lidar-targt")


@pytest.mark.parametrize("name", LIDAR_ENVS)
def test_start_and_goal_sampling_respects_its_distances(name):
    env = make_env(name, num_envs=64, seed=3, n_agents=16)
    r = env.cfg.agent_radius
    for pts in (env.states[..., :2], env.goals):
        d = torch.cdist(pts, pts) + torch.eye(16) * 10
        assert (d > 2.2 * r).all()
        sdf, _ = rectangle_distance(pts, env.centers, env.sizes, env.angles)
        assert (sdf >= 1.1 * r).all()
        assert ((pts >= 0) & (pts <= env.cfg.area_size)).all()
    lo, hi = env.cfg.obstacle_size_range
    assert ((env.sizes >= lo) & (env.sizes <= hi)).all()
    assert ((env.centers >= 0) & (env.centers <= env.cfg.area_size)).all()
    v = env.velocity(env.states)
    assert (v == 0).all()


def _set_state(env, states, goals):
    env.states = torch.as_tensor(states, dtype=env.dtype).reshape(1, env.n_agents, -1).clone()
    env.goals = torch.as_tensor(goals, dtype=env.dtype).reshape(1, env.n_agents, 2).clone()
    env._cache.clear()


def test_double_integrator_step_and_clipping_match_dgppo():
    env = make_env("lidar-target", n_agents=3, n_obstacles=0)
    s = np.array([[0.5, 0.5, 0.1, -0.2], [1.49, 0.01, 0.45, -0.45], [0.2, 0.3, 0.0, 0.0]])
    _set_state(env, s, [[1, 1], [1, 1], [1, 1]])
    u = np.array([[0.5, -1.0], [1.0, -1.0], [2.0, -3.0]])  # the last one is clipped to [-1, 1]
    env.step(torch.tensor(u, dtype=torch.float32).unsqueeze(0))
    uc = np.clip(u, -1, 1)
    expected = s + 0.03 * np.concatenate([s[:, 2:], 10 * uc], 1)
    expected[:, :2] = np.clip(expected[:, :2], 0, 1.5)
    expected[:, 2:] = np.clip(expected[:, 2:], -0.5, 0.5)
    assert np.allclose(env.states[0].numpy(), expected, atol=1e-6)


def test_bicycle_step_matches_dgppo():
    env = make_env("lidar-bicycle-target", n_agents=3, n_obstacles=0)
    th = np.array([0.3, 2.0, -1.0])
    v = np.array([0.2, -0.4, 0.45])
    s = np.stack([[0.5, 1.0, 1.4], [0.5, 0.2, 0.7], np.cos(th), np.sin(th), v], 1)
    _set_state(env, s, np.ones((3, 2)))
    u = np.array([[0.5, 0.3], [-1.0, 1.0], [0.2, 1.0]])
    env.step(torch.tensor(u, dtype=torch.float32).unsqueeze(0))
    th_next = th + v * u[:, 0] * 0.03 * 10
    px = np.clip(s[:, 0] + v * np.cos(th) * 0.03, 0, 1.5)
    py = np.clip(s[:, 1] + v * np.sin(th) * 0.03, 0, 1.5)
    expected = np.stack([px, py, np.cos(th_next), np.sin(th_next), np.clip(v + u[:, 1] * 0.3, -0.5, 0.5)], 1)
    assert np.allclose(env.states[0].numpy(), expected, atol=1e-6)


def test_reward_matches_hand_computation():
    s = np.array([[0.2, 0.2, 0, 0], [1.0, 1.0, 0, 0], [0.5, 1.2, 0, 0]])
    goals = np.array([[0.2, 0.205], [1.3, 1.4], [0.1, 0.1]])
    u = np.array([[0.5, 0.5], [-1.0, 0.0], [0.0, 0.2]])
    env = make_env("lidar-target", n_agents=3, n_obstacles=0)
    _set_state(env, s, goals)
    r = float(env.reward(torch.tensor(u, dtype=torch.float32).unsqueeze(0)))
    d = np.linalg.norm(s[:, :2] - goals, axis=1)
    expected = -0.01 * d.mean() - 0.001 * (d > 0.01).mean() - 0.0001 * (np.linalg.norm(u, axis=1) ** 2).mean()
    assert r == pytest.approx(expected, rel=1e-5)
    spread = make_env("lidar-spread", n_agents=3, n_obstacles=0)
    _set_state(spread, s, goals)
    r = float(spread.reward(torch.tensor(u, dtype=torch.float32).unsqueeze(0)))
    dj = np.linalg.norm(goals[:, None] - s[None, :, :2], axis=-1).min(1)
    expected = -0.01 * dj.mean() - 0.001 * (dj > 0.01).mean() - 0.0001 * (np.linalg.norm(u, axis=1) ** 2).mean()
    assert r == pytest.approx(expected, rel=1e-5)


def test_intrinsic_reward_matches_hand_computation():
    from hmarl_cbf.config import RewardConfig

    s = np.array([[0.2, 0.2, 0.1, 0.0], [1.0, 1.0, 0.0, 0.3], [0.5, 1.2, 0.0, 0.0]])
    goals = np.array([[0.2, 0.25], [1.3, 1.4], [0.1, 0.1]])  # agent 0 within 2r = 0.1 of its goal
    env = make_env("lidar-target", n_agents=3, n_obstacles=0)
    _set_state(env, s, goals)
    pre = env.intrinsic_pre() + 0.01  # as if each agent came 0.01 closer this step
    u = torch.tensor([[[0.5, 0.5], [-1.0, 0.0], [0.0, 0.2]]])
    target = torch.tensor([[[0.0, 0.0], [0.0, 0.5], [0.2, 0.0]]])
    rc = RewardConfig(c1=0.01, c2=0.1, c5=0.05, c6=0.2)
    r = env.intrinsic_reward(u, target, pre, rc)[0].numpy()
    v_err = ((s[:, 2:] - target[0].numpy()) ** 2).sum(1) / 0.5**2
    expected = (-0.01 * (u[0].numpy() ** 2).sum(1) - 0.1 * v_err + 0.05 * 0.01 / (0.5 * 0.03)
                + 0.2 * np.array([1.0, 0.0, 0.0]))
    assert r == pytest.approx(expected, rel=1e-4)


def test_cost_and_exact_clearance_match_hand_computation():
    env = make_env("lidar-target", n_agents=3, n_obstacles=1)
    env.centers = torch.tensor([[[0.8, 0.8]]])
    env.sizes = torch.tensor([[[0.2, 0.1]]])
    env.angles = torch.tensor([[0.0]])
    s = np.array([[0.3, 0.3, 0, 0], [0.38, 0.3, 0, 0], [0.8, 0.88, 0, 0]])  # agents 0-1 overlap; 2 near the box
    _set_state(env, s, np.ones((3, 2)))
    from hmarl_cbf.envs.lidar.geometry import lidar_scan

    env.hits, env.hit_dist = lidar_scan(env.states[..., :2], env.centers, env.sizes, env.angles, 32, 0.5, 8)
    cost = env.cost()[0].numpy()
    r = 0.05
    assert cost[0, 0] == pytest.approx(2 * r - 0.08, abs=1e-6) and cost[0, 0] > 0
    d2 = min(np.linalg.norm(s[2, :2] - s[0, :2]), np.linalg.norm(s[2, :2] - s[1, :2]))
    assert cost[2, 0] == pytest.approx(2 * r - d2, abs=1e-6)
    # agent 2 sits 0.03 above the box's top face; the ray straight down (angle -pi/2) hits it
    assert cost[2, 1] == pytest.approx(r - 0.03, abs=1e-5)
    agent, obstacle = env.exact_clearance()
    assert float(agent[0, 0]) == pytest.approx(0.08 - 2 * r, abs=1e-6)
    assert float(obstacle[0, 2]) == pytest.approx(0.03 - r, abs=1e-6)


def _segment_lidar(p, corners, n_rays, rng):
    """Independent reference: ray–segment intersection with every rectangle edge (float64)."""
    out = []
    for th in ray_angles(n_rays, torch.float64).numpy():
        d = np.array([math.cos(th), math.sin(th)]) * rng
        best = MISS_FRACTION
        for poly in corners:
            for k in range(4):
                a, b = poly[k], poly[(k + 1) % 4]
                m = np.array([[d[0], a[0] - b[0]], [d[1], a[1] - b[1]]])
                if abs(np.linalg.det(m)) < 1e-12:
                    continue
                t, s = np.linalg.solve(m, a - p)
                if 0 <= t <= 1 and 0 <= s <= 1:
                    best = min(best, t)
        out.append(best)
    return np.array(out)


def test_lidar_hits_match_an_independent_ray_segment_computation():
    env = make_env("lidar-target", num_envs=8, seed=11, n_agents=6, n_obstacles=4)
    c = env.cfg
    from hmarl_cbf.envs.lidar.geometry import lidar_scan

    hits, dist = lidar_scan(env.states[..., :2].double(), env.centers.double(), env.sizes.double(),
                            env.angles.double(), c.n_rays, c.comm_radius, c.top_k_rays)
    corners = rectangle_corners(env.centers.double(), env.sizes.double(), env.angles.double()).numpy()
    n_hits = 0
    for b in range(8):
        for i in range(6):
            p = env.states[b, i, :2].double().numpy()
            ref = np.sort(_segment_lidar(p, corners[b], c.n_rays, c.comm_radius))[: c.top_k_rays] * c.comm_radius
            assert np.allclose(dist[b, i].numpy(), ref, rtol=1e-9, atol=1e-9)
            n_hits += int((ref < c.comm_radius).sum())
            real = dist[b, i].numpy() < c.comm_radius
            assert np.allclose(np.linalg.norm(hits[b, i].numpy() - p, axis=-1)[real], dist[b, i].numpy()[real])
    assert n_hits > 20  # the comparison exercised real hits, not only misses


def test_exact_rectangle_distance_matches_dense_boundary_sampling():
    g = torch.Generator().manual_seed(0)
    centers = torch.rand(1, 3, 2, generator=g, dtype=torch.float64)
    sizes = 0.1 + 0.2 * torch.rand(1, 3, 2, generator=g, dtype=torch.float64)
    angles = 2 * math.pi * torch.rand(1, 3, generator=g, dtype=torch.float64)
    pts = torch.rand(1, 200, 2, generator=g, dtype=torch.float64) * 1.5 - 0.2
    sdf, normal = rectangle_distance(pts, centers, sizes, angles)
    corners = rectangle_corners(centers, sizes, angles)[0]
    t = torch.linspace(0, 1, 4001, dtype=torch.float64)
    for o in range(3):
        edge_pts = torch.cat([corners[o, k] + t[:, None] * (corners[o, (k + 1) % 4] - corners[o, k]) for k in range(4)])
        d = torch.cdist(pts[0], edge_pts).amin(-1)
        outside = sdf[0, :, o] > 0
        assert torch.allclose(sdf[0, outside, o], d[outside], atol=1e-4)
        assert torch.allclose(-sdf[0, ~outside, o], d[~outside], atol=1e-4)
        # the normal's half-plane supports the rectangle: n·q ≤ n·p − sdf for all corners q
        n = normal[0, :, o]
        lhs = (n.unsqueeze(1) * corners[o].unsqueeze(0)).sum(-1)  # [P, 4]
        rhs = (n * pts[0]).sum(-1) - sdf[0, :, o]
        assert (lhs <= rhs.unsqueeze(-1) + 1e-12).all()


@pytest.mark.parametrize("name", LIDAR_ENVS)
def test_observation_layout(name):
    env = make_env(name, num_envs=2, seed=5, n_agents=4)
    obs = env.observation()
    sd = env.state_dim
    assert torch.allclose(obs[..., :sd], env.states)
    goal = obs[..., sd: sd + 2 * (4 if name == "lidar-spread" else 1)]
    if name == "lidar-spread":
        assert torch.allclose(goal.reshape(2, 4, 4, 2), env.goals.unsqueeze(1) - env.states[..., None, :2])
    else:
        assert torch.allclose(goal, env.goals - env.states[..., :2])
    # the lidar masks (last 8 entries) flag exactly the returns closer than 0.4
    assert torch.equal(obs[..., -8:].bool(), env.hit_dist < 0.4)


@pytest.mark.parametrize("name", LIDAR_ENVS)
def test_pettingzoo_api(name):
    from pettingzoo.test import parallel_api_test

    from hmarl_cbf.envs.pettingzoo import make_parallel_env

    parallel_api_test(make_parallel_env(name, n_agents=3, max_steps=40), num_cycles=60)
    env = make_parallel_env(name, n_agents=3, safety_filter=True, max_steps=10)
    obs, _ = env.reset(seed=0)
    assert set(obs) == {"agent_0", "agent_1", "agent_2"} and env.state().shape == env.state_space.shape
    assert all(o[-1] == 1.0 for o in obs.values())  # every slot alive (the last entry)
    _, rewards, _, trunc, infos = env.step({a: env.action_space(a).sample() for a in env.agents})
    assert len(set(rewards.values())) == 1 and infos["agent_0"]["cost"].shape == (2,)
    assert "qp_infeasible" in infos["agent_0"] and not any(trunc.values())
