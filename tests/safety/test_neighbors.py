"""nearest_neighbors: the k nearest live agents within the sensing radius."""

import pytest
import torch

from hmarl_cbf.safety import nearest_neighbors


def test_nearest_neighbors_orders_masks_and_respects_alive():
    # agents on a line at x = 0, 1, 3, 10 (state [x, y, vx, vy])
    xs = torch.tensor([0.0, 1.0, 3.0, 10.0])
    states = torch.stack([xs, torch.zeros(4), xs * 0.1, torch.zeros(4)], -1).unsqueeze(0)
    others, mask = nearest_neighbors(states, k=2, radius=2.5)
    assert others.shape == (1, 4, 2, 4) and mask.shape == (1, 4, 2)
    assert others[0, 0, :, 0].tolist() == [1.0, 0.0]  # nearest first; masked slot = itself
    assert mask[0, 0].tolist() == [True, False]  # x = 3 is beyond the radius of agent 0
    assert mask[0, 3].tolist() == [False, False]  # agent at 10 sees nobody
    assert torch.equal(others[0, 3, 0], states[0, 3])  # masked slots hold the agent itself
    alive = torch.tensor([[True, False, True, True]])
    others, mask = nearest_neighbors(states, k=2, radius=5.0, alive=alive)
    assert others[0, 0, 0, 0] == 3.0 and mask[0, 0].tolist() == [True, False]
    assert not mask[0, 1].any()  # a dead agent has no neighbours


def test_too_many_neighbours_is_a_clear_error():
    with pytest.raises(ValueError, match="k = 4"):
        nearest_neighbors(torch.zeros(1, 3, 4), k=4)
