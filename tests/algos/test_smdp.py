"""Semi-Markov returns / GAE with asynchronous terminations, and the revised low-level reward."""

from __future__ import annotations

import pytest
import torch

from hmarl_cbf.algos.smdp import gae, revised_low_reward, segment_values, smdp_gae


def _one_agent(x):
    return torch.tensor(x, dtype=torch.float64).reshape(-1, 1, 1)


def test_smdp_gae_matches_hand_computation_for_asynchronous_skills():
    g, lam = 0.9, 0.8
    # agent A: skills start at t = 0 (3 steps) and t = 3 (2 steps, truncated at T = 5)
    # agent B: one skill at t = 0 that runs for 1 step, then one of 4 steps
    r = torch.tensor([[1.0, 2.0], [2.0, 0.0], [3.0, 1.0], [4.0, 1.0], [5.0, 2.0]], dtype=torch.float64)
    decide = torch.tensor([[1, 1], [0, 1], [0, 0], [1, 0], [0, 0]], dtype=torch.bool)
    v = torch.tensor([[0.5, 0.2], [9, 0.4], [9, 9], [0.7, 9], [9, 9]], dtype=torch.float64)  # 9: never read
    last = torch.tensor([0.3, 0.6], dtype=torch.float64)
    adv, ret, k = smdp_gae(r.unsqueeze(1), decide.unsqueeze(1), v.unsqueeze(1), last.unsqueeze(0), g, lam)
    adv, ret, k = adv[:, 0], ret[:, 0], k[:, 0]
    # agent A, segment 2: R = 4 + 0.9·5, k = 2, bootstrap 0.3
    a_a2 = 4 + g * 5 + g**2 * 0.3 - 0.7
    a_a1 = 1 + g * 2 + g**2 * 3 + g**3 * 0.7 - 0.5 + g**3 * lam * a_a2
    # agent B: segment 2 (t = 1..4): R = 0 + .9·1 + .81·1 + .729·2, k = 4
    a_b2 = 0 + g * 1 + g**2 * 1 + g**3 * 2 + g**4 * 0.6 - 0.4
    a_b1 = 2 + g * 0.4 - 0.2 + g * lam * a_b2
    assert adv[3, 0] == pytest.approx(a_a2) and adv[0, 0] == pytest.approx(a_a1)
    assert adv[1, 1] == pytest.approx(a_b2) and adv[0, 1] == pytest.approx(a_b1)
    assert (adv[~decide] == 0).all() and ret[0, 0] == pytest.approx(a_a1 + 0.5)
    assert k[:, 0].tolist() == [3, 0, 0, 2, 0] and k[:, 1].tolist() == [1, 4, 0, 0, 0]
    seg = segment_values(adv.unsqueeze(1), decide.unsqueeze(1))[:, 0]
    assert seg[:, 0].tolist() == pytest.approx([a_a1] * 3 + [a_a2] * 2)
    with pytest.raises(ValueError, match="t = 0"):
        smdp_gae(r.unsqueeze(1), torch.zeros_like(decide).unsqueeze(1), v.unsqueeze(1), last.unsqueeze(0), g, lam)


def test_one_step_skills_reduce_to_ordinary_gae():
    g = torch.Generator().manual_seed(0)
    r, v = torch.randn(6, 2, 3, generator=g), torch.randn(6, 2, 3, generator=g)
    last = torch.randn(2, 3, generator=g)
    a1, r1, _ = smdp_gae(r, torch.ones(6, 2, 3, dtype=torch.bool), v, last, 0.97, 0.9)
    a2, r2 = gae(r, v, last, 0.97, 0.9)
    assert torch.allclose(a1, a2) and torch.allclose(r1, r2)


def test_revised_low_reward():
    a = torch.tensor([2.0, -4.0])
    rl = torch.tensor([1.0, 1.0])
    assert revised_low_reward(a, rl, 0.25, 4).tolist() == pytest.approx([0.25 * 0.5 + 0.75, 0.25 * -1 + 0.75])
    assert torch.equal(revised_low_reward(a, rl, 0.0, 4), rl)


def test_terminal_vehicle_is_not_bootstrapped_into_the_next_one():
    """A slot whose vehicle crashed at t = 1 (terminal) gets a new vehicle deciding at t = 2:
    the first vehicle's segment ends with its own rewards, the new one's is independent."""
    g, lam = 0.9, 0.8
    r = _one_agent([1.0, -10.0, 2.0, 3.0])
    decide = _one_agent([1, 0, 1, 0]).bool()
    term = _one_agent([0, 1, 0, 0]).bool()
    v = _one_agent([0.5, 9, 0.4, 9])
    last = torch.tensor([[0.6]], dtype=torch.float64)
    adv, ret, k = smdp_gae(r, decide, v, last, g, lam, terminal=term)
    a_new = 2 + g * 3 + g**2 * 0.6 - 0.4
    a_old = 1 + g * -10 - 0.5  # no bootstrap, no λ-trace from the next vehicle
    assert adv[2, 0, 0] == pytest.approx(a_new) and adv[0, 0, 0] == pytest.approx(a_old)
    assert k[:, 0, 0].tolist() == [2, 0, 2, 0]
    # per-step GAE: no value crosses the terminal either
    vs = _one_agent([0.5, 0.1, 0.4, 0.2])
    adv_l, _ = gae(r, vs, last, g, lam, terminal=term)
    d1 = -10 - 0.1
    d0 = 1 + g * 0.1 - 0.5
    assert adv_l[1, 0, 0] == pytest.approx(d1) and adv_l[0, 0, 0] == pytest.approx(d0 + g * lam * d1)
    d3 = 3 + g * 0.6 - 0.2
    assert adv_l[2, 0, 0] == pytest.approx(2 + g * 0.2 - 0.4 + g * lam * d3)
