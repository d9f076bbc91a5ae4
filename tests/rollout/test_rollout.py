"""Rollouts without learning: metrics, zero violations where the QP is feasible, trajectories."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hmarl_cbf.cli import main
from hmarl_cbf.envs import env_names
from hmarl_cbf.report.trajectories import load_trajectories
from hmarl_cbf.rollout import run_episodes
from hmarl_cbf.rollout.episodes import pad_steps

METRIC_KEYS = ["safety_rate", "safety_rate_exact", "reward", "success_rate", "min_barrier", "violations",
               "qp_infeasible_rate", "qp_fallback_rate", "mean_slack", "qp_solve_ms", "sps", "agent_sps"]


@pytest.mark.parametrize("name", env_names("lidar"))
def test_uniform_skills_through_the_safety_layer_never_collide_where_the_qp_is_feasible(name):
    r = run_episodes(name, episodes=12, seed=3, env_args={"n_agents": 8})
    m = r.metrics
    for key in METRIC_KEYS:
        assert key in m and np.isfinite(m[key])
    assert m["violations_when_feasible"] == 0
    assert m["qp_fallback_rate"] == 0.0
    assert 0.0 <= m["qp_infeasible_rate"] < 0.05
    assert m["safety_rate_exact"] >= 0.95 and m["min_barrier"] > -0.02
    assert len(r.per_episode["reward"]) == 12 and m["reward"] < 0


def test_the_same_seed_gives_the_same_metrics():
    a = run_episodes("lidar-target", episodes=3, seed=5, env_args={"n_agents": 4, "max_steps": 20})
    b = run_episodes("lidar-target", episodes=3, seed=5, env_args={"n_agents": 4, "max_steps": 20})
    c = run_episodes("lidar-target", episodes=3, seed=6, env_args={"n_agents": 4, "max_steps": 20})
    assert a.per_episode["reward"] == b.per_episode["reward"] != c.per_episode["reward"]


def test_batches_of_different_lengths_are_padded_with_steps_where_no_one_is_alive():
    alive = [np.ones((1, 5, 3), bool), np.ones((2, 3, 3), bool)]
    pos = [np.full((1, 5, 3, 2), 1.0), np.full((2, 3, 3, 2), 2.0)]
    a, p = np.concatenate(pad_steps(alive)), np.concatenate(pad_steps(pos))
    assert a.shape == (3, 5, 3) and p.shape == (3, 5, 3, 2)
    assert a[0].all() and a[1:, :3].all() and not a[1:, 3:].any()
    assert (p[0] == 1).all() and (p[1:, :3] == 2).all() and (p[1:, 3:] == 0).all()


def test_cli_rollout_writes_metrics_trajectories_and_pictures(tmp_path):
    out = tmp_path / "m.json"
    npz, gif, png = tmp_path / "t.npz", tmp_path / "e.gif", tmp_path / "p.png"
    rc = main(["rollout", "--env", "lidar-spread", "--episodes", "3", "--batch", "2", "--seed", "1",
               "--env-arg", "n_agents=4", "--env-arg", "max_steps=12", "--json", str(out),
               "--trajectories", str(npz), "--gif", str(gif), "--picture", str(png)])
    assert rc == 0
    data = json.loads(out.read_text())
    for key in METRIC_KEYS:
        assert key in data
    assert data["config"]["env_args"] == {"n_agents": "4", "max_steps": "12"}
    traj = load_trajectories(npz)
    assert traj["positions"].shape == (3, 12, 4, 2) and traj["qp_feasible"].shape == (3, 12, 4)
    assert traj["headings"].shape == (3, 12, 4) and traj["skills"].max() < 4
    assert traj["obstacle_centers"].shape == (3, 3, 2) and float(traj["agent_radius"]) == 0.05
    assert gif.stat().st_size > 1000 and png.stat().st_size > 1000
    assert main(["rollout", "--env", "lidar-target", "--env-arg", "n_agnts=3"]) == 2
    assert main(["rollout", "--env", "lidar-target", "--policy", "greedy"]) == 2


def test_trails_coloured_by_skill_follow_the_skill_each_agent_ran(tmp_path):
    """Two agents over three steps; agent 0 runs skill 0, 0, 2 and agent 1 runs skill 1
    throughout. Coloured by skill, agent 0's last shade has skill 2's hue and its first skill
    0's; agent 1 keeps skill 1's hue, darker step by step. Coloured by agent, each agent keeps
    its own hue. A rollout's trajectory file holds the skills' names, and `hmarl render
    --color-by skill` draws from it."""
    import colorsys

    from hmarl_cbf.report.render import skill_colors, trail_colors

    traj = {"positions": np.zeros((1, 3, 2, 2)), "skills": np.array([[[0, 1], [0, 1], [2, 1]]])}
    shades = trail_colors(traj, 0, [0, 1, 2], "skill")
    hue = lambda c: colorsys.rgb_to_hls(*c)[0]  # noqa: E731
    palette = skill_colors(3)
    assert abs(hue(shades[2, 0]) - hue(palette[2])) < 1e-6 and abs(hue(shades[0, 0]) - hue(palette[0])) < 1e-6
    assert all(abs(hue(shades[j, 1]) - hue(palette[1])) < 1e-6 for j in range(3))
    light = [colorsys.rgb_to_hls(*shades[j, 1])[1] for j in range(3)]
    assert light[0] > light[1] > light[2]
    by_agent = trail_colors(traj, 0, [0, 1, 2], "agent")
    assert abs(hue(by_agent[0, 0]) - hue(by_agent[2, 0])) < 1e-6
    assert abs(hue(by_agent[0, 0]) - hue(by_agent[0, 1])) > 0.1

    npz, png = tmp_path / "t.npz", tmp_path / "skills.png"
    assert main(["rollout", "--env", "lidar-target", "--episodes", "1", "--env-arg", "n_agents=3",
                 "--env-arg", "max_steps=12", "--trajectories", str(npz)]) == 0
    saved = load_trajectories(npz)
    assert list(saved["skill_names"]) == ["speed_up", "slow_down", "turn_left", "turn_right"]
    assert main(["render", str(npz), "--picture", str(png), "--color-by", "skill"]) == 0
    assert png.stat().st_size > 1000
