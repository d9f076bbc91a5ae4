"""The four LiDAR skills: targets fixed at initiation, termination, availability."""

from __future__ import annotations

import math

import pytest
import torch

from hmarl_cbf.envs import make_env
from hmarl_cbf.skills import LidarSkillConfig, lidar_skills


def _env_with_velocity(v):
    env = make_env("lidar-target", num_envs=1, n_agents=len(v), n_obstacles=0)
    env.states[0, :, 2:4] = torch.tensor(v, dtype=torch.float32)
    env._cache.clear()
    return env


def test_targets_follow_the_paper_definitions():
    cfg = LidarSkillConfig(delta_v=0.2, delta_theta=math.pi / 4, turn_speed=0.2)
    skills = lidar_skills(cfg, v_max=0.5)
    assert skills.names == ["speed_up", "slow_down", "turn_left", "turn_right"]
    env = _env_with_velocity([[0.3, 0.0]] * 4)
    skills.start(env, torch.tensor([[0, 1, 2, 3]]))
    t = skills.clf_targets()["velocity"][0]
    s = math.sqrt(0.5)
    expected = torch.tensor([[0.5, 0.0], [0.1, 0.0], [0.3 * s, 0.3 * s], [0.3 * s, -0.3 * s]])
    assert torch.allclose(t, expected, atol=1e-6)


def test_at_rest_a_double_integrator_skill_heads_for_the_goal():
    env = _env_with_velocity([[0.0, 0.0]])
    env.goals[0, 0] = env.states[0, 0, :2] + torch.tensor([0.0, 0.3])
    skills = lidar_skills()
    skills.start(env, torch.tensor([[0]]))
    assert torch.allclose(skills.target[0, 0], torch.tensor([0.0, 0.2]), atol=1e-6)


def test_slowing_down_at_rest_holds_still_and_ends_at_once():
    env = _env_with_velocity([[0.0, 0.0]])
    skills = lidar_skills()
    skills.start(env, torch.tensor([[1]]))
    assert torch.equal(skills.target[0, 0], torch.zeros(2))
    assert skills.advance(env).tolist() == [[True]]  # the agent decides again next step


def test_targets_are_fixed_at_initiation_and_skills_end_on_target_or_timeout():
    env = _env_with_velocity([[0.3, 0.0], [0.3, 0.0]])
    skills = lidar_skills(LidarSkillConfig(t_max=3, tolerance=0.05))
    skills.start(env, torch.tensor([[0, 1]]))
    first = skills.target.clone()
    env.states[0, 0, 2:4] = torch.tensor([0.48, 0.0])  # agent 0 reached 0.5 (within tolerance)
    env.states[0, 1, 2:4] = torch.tensor([0.3, 0.0])
    ended = skills.advance(env)
    assert torch.equal(skills.target, first)  # targets do not move with the state
    assert ended.tolist() == [[True, False]]
    # agent 1 never reaches its target: it times out after t_max steps
    assert skills.advance(env).tolist()[0][1] is False
    assert skills.advance(env).tolist()[0][1] is True
    # restarting only agent 1 keeps agent 0's skill and counter
    skills.start(env, torch.tensor([[3, 2]]), torch.tensor([[False, True]]))
    assert skills.skill.tolist() == [[0, 2]] and skills.elapsed.tolist() == [[3, 0]]


def test_availability_masks():
    env = _env_with_velocity([[0.0, 0.0], [0.5, 0.0], [0.2, 0.0]])
    avail = lidar_skills().availability(env)[0]
    assert avail.tolist() == [[True, True, True, True], [False, True, True, True], [True, True, True, True]]
    with pytest.raises(ValueError, match="skill indices"):
        lidar_skills().start(env, torch.tensor([[0, 4, 1]]))


def test_restarting_some_agents_sets_exactly_their_skills_targets():
    """A partial restart computes only the starting skills' targets: each restarted agent gets
    its own skill's target, the others keep theirs, whatever mix of skills starts."""
    from hmarl_cbf.skills.base import Skill, SkillSet

    calls = []

    def target_of(k):
        def fn(env):
            calls.append(k)
            return (10.0 * k + torch.arange(6.0)).view(1, 6, 1).expand(1, 6, 2).clone()
        return fn

    never = lambda env, t: torch.zeros(1, 6, dtype=torch.bool)  # noqa: E731
    skills = SkillSet([Skill(f"s{k}", lambda env: torch.ones(1, 6, dtype=torch.bool), target_of(k), never)
                       for k in range(4)], "velocity", t_max=5)
    skills.start(None, torch.tensor([[0, 1, 2, 3, 0, 1]]))  # fresh: every skill's target
    assert sorted(calls) == [0, 1, 2, 3]
    calls.clear()
    mask = torch.tensor([[True, False, True, False, True, False]])
    skills.start(None, torch.tensor([[3, 0, 1, 0, 3, 2]]), mask)
    assert sorted(calls) == [1, 3]  # only the skills that start
    expected = torch.tensor([30.0, 11.0, 12.0, 33.0, 34.0, 15.0])  # agents 1, 3, 5 kept their first targets
    assert torch.equal(skills.target[0, :, 0], expected)
    assert skills.skill.tolist() == [[3, 1, 1, 3, 3, 1]] and skills.elapsed.tolist() == [[0] * 6]
