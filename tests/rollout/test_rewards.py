"""Every reward term against a hand computation: the high level's stage cost (env reward, CBF
penalty over the true clearances, skill-switch cost, group sums), the low level's infeasible-QP
penalty, and the driving suite's intrinsic reward (the appendix's equation)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest
import torch

from hmarl_cbf.config import RewardConfig
from hmarl_cbf.envs.metadrive.env import HEADING_GAIN, HEADING_MAX, LATERAL_TIME, MetaDriveEnv
from hmarl_cbf.rollout.collector import high_level_reward, low_level_reward

NAN, INF = float("nan"), float("inf")


def test_the_high_level_reward_is_the_team_reward_with_the_cbf_penalty_and_switch_cost():
    """Team reward 2, penalty p = 2 over clearances −0.5 (agent 0), −0.25 (agent 1), and NaN /
    ±inf (no such object: 0): 2 + 2·(−0.75) = 0.5; two of three agents switched at a cost of
    0.3: 0.5 − 0.3·2/3 = 0.3, the same for every agent."""
    rc = RewardConfig(cbf_penalty=2.0, skill_switch_cost=0.3)
    clear = {"vehicles": torch.tensor([[-0.5, 0.3, NAN]]), "obstacles": torch.tensor([[INF, -0.25, -INF]])}
    switched = torch.tensor([[True, False, True]])
    r = high_level_reward(torch.tensor([2.0]), clear, switched, rc)
    assert r[0].tolist() == pytest.approx([0.3, 0.3, 0.3])


def test_with_grouping_each_agent_gets_its_groups_sum():
    """Groups {0, 1} and {2}; per-agent rewards 1, 2, 3; the same penalties and switches:
    agent 0: 1 + 2·(−0.5) − 0.3/3 = −0.1, agent 1: 2 + 2·(−0.25) = 1.5, agent 2: 3 − 0.1 = 2.9;
    group sums 1.4, 1.4, 2.9."""
    rc = RewardConfig(cbf_penalty=2.0, skill_switch_cost=0.3)
    clear = {"vehicles": torch.tensor([[-0.5, 0.3, NAN]]), "obstacles": torch.tensor([[INF, -0.25, -INF]])}
    members = torch.tensor([[[True, True, False], [True, True, False], [False, False, True]]])
    r = high_level_reward(torch.tensor([2.0]), clear, torch.tensor([[True, False, True]]), rc, members,
                          torch.tensor([[1.0, 2.0, 3.0]]))
    assert r[0].tolist() == pytest.approx([1.4, 1.4, 2.9])


def test_the_low_level_pays_for_an_infeasible_qp():
    rc = RewardConfig(infeasible_penalty=0.5)
    r = low_level_reward(torch.tensor([[1.0, -0.5]]), torch.tensor([[False, True]]), rc)
    assert r.tolist() == [[1.0, -1.0]]


def test_the_driving_intrinsic_reward_is_the_appendix_equation():
    """``r_L = −c1‖u‖² − c2((v − v_des)/v_des)² − c3((ψ − ψ_des)/π)² − c4 d²``. Vehicle 0 on its
    lane's centre (ψ_des = 0): u = (0.2, −1), v = 8 against 10, ψ = 0.1. Vehicle 1 0.5 m left of
    the centre at 4 m/s (v_des 0.5: the speed term's scale is at least 1 m/s), ψ = 0: the
    desired heading turns it back, ψ_des = ψ_max·tanh(k(v)·(0 − 0.5)/ψ_max) with the heading
    CLF's gain k(v) = min(k_max, 1/(T_lat v))."""
    rc = RewardConfig(c1=0.01, c2=0.1, c3=0.2, c4=0.05)
    x = torch.tensor([[[0.0, 0.0, 0.1, 8.0, 0.0], [0.0, 0.5, 0.0, 4.0, 0.0]]], dtype=torch.float64)
    env = SimpleNamespace(states=x, lateral_target=lambda lane: torch.zeros_like(lane))
    u = torch.tensor([[[0.2, -1.0], [0.0, 0.0]]], dtype=torch.float64)
    target = torch.tensor([[[10.0, -1.0, 0.0], [0.5, -1.0, 0.0]]], dtype=torch.float64)
    r = MetaDriveEnv.intrinsic_reward(env, u, target, None, rc)[0].tolist()
    r0 = -0.01 * (0.04 + 1.0) - 0.1 * (2.0 / 10.0) ** 2 - 0.2 * (0.1 / math.pi) ** 2
    k = min(HEADING_GAIN, 1.0 / (LATERAL_TIME * 4.0))
    psi_des = HEADING_MAX * math.tanh(k * -0.5 / HEADING_MAX)
    r1 = -0.1 * (3.5 / 1.0) ** 2 - 0.2 * (psi_des / math.pi) ** 2 - 0.05 * 0.25
    assert r == pytest.approx([r0, r1], rel=1e-9)
