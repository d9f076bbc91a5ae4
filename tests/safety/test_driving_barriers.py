"""The driving suite's road barriers: the route's speed limit and the heading limit, their
closed-form and compiled rows against autodiff, the geometric claim behind the road corridor,
and relaxation that never softens a hard family."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from hmarl_cbf.qp import QPStatus
from hmarl_cbf.safety import (
    FrenetBicycle,
    SafetyInputs,
    SafetyLayer,
    UnicycleBicycle,
    corridor,
    frenet_ellipse_distance,
    frenet_heading_limit,
    speed_limit,
)
from hmarl_cbf.safety.class_k import linear
from hmarl_cbf.safety.lie import cbf_rows

D64 = torch.float64
DYN = FrenetBicycle(wheelbase=2.47)


def _states(seed: int, A: int = 40) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    u = lambda *s: torch.rand(*s, generator=g, dtype=D64)  # noqa: E731
    return torch.stack([20 * u(A), 2 * u(A) - 1, 0.6 * u(A) - 0.3, 12 * u(A), 0.3 * (u(A) - 0.5)], -1)


@pytest.mark.parametrize("family", ["speed", "heading"])
def test_closed_form_and_compiled_rows_equal_autodiff(family):
    """Rows from the hand derivation, the compiled kernel and autodiff of ``b`` agree; masked
    slots get ``G = 0, h = b = +inf``; other dynamics get no closed form."""
    x = _states(1)
    A = x.shape[0]
    if family == "speed":
        bar, y = speed_limit("limit"), (5 + 10 * torch.rand(A, 1, generator=torch.Generator().manual_seed(2),
                                                             dtype=D64))
    else:
        bar, y = frenet_heading_limit("heading", 0.25), None
    gains = 0.5 + torch.rand(A, bar.n_values, 1, generator=torch.Generator().manual_seed(3), dtype=D64)
    G_a, h_a, b_a = bar.analytic(x, y, x.new_zeros(A, 0), DYN, gains)
    alphas = [lambda v: linear(v, gains[..., 0])]
    G_d, h_d, b_d = cbf_rows(lambda a, o: bar.fn(a, o, None), x, y, DYN, None, 1, alphas)
    for a, d in ((G_a, G_d), (h_a, h_d), (b_a, b_d)):
        assert torch.allclose(a, d, rtol=1e-10, atol=1e-12)
    mask = np.random.default_rng(0).random((A, bar.n_values)) < 0.7
    G_c, h_c, b_c = bar.compiled(DYN)(x.numpy(), None if y is None else y.numpy(), None, gains.numpy(), mask)
    assert np.allclose(G_c[mask], G_a.numpy()[mask], atol=1e-12) and np.allclose(h_c[mask], h_a.numpy()[mask])
    assert np.allclose(b_c[mask], b_a.numpy()[mask])
    assert (G_c[~mask] == 0).all() and (h_c[~mask] == math.inf).all() and (b_c[~mask] == math.inf).all()
    assert (np.count_nonzero(G_c, -1) <= 1).all()  # one control per row: folded into its bounds
    assert bar.analytic(x, y, x.new_zeros(A, 0), UnicycleBicycle(), gains) is None


def test_heading_limit_and_corridor_keep_the_whole_body_on_the_road():
    """The claim the driving layer rests on, by dense sampling: with ``|ψ| ≤ ψ_max`` and the
    centre ``d`` at least ``e(ψ_max) + m`` from each edge, every corner of the 4.515 × 1.852 m
    body is at least ``m`` inside both edges (a straight lane: lateral = ``d``)."""
    from hmarl_cbf.envs.metadrive.env import body_extent
    from hmarl_cbf.envs.metadrive.worker import VEHICLE_LENGTH, VEHICLE_WIDTH

    limit, margin, lo, hi = 0.25, 0.15, -1.75, 5.25
    e = body_extent(limit) + margin
    rng = np.random.default_rng(0)
    psi = rng.uniform(-limit, limit, 20000)
    d = rng.uniform(lo + e, hi - e, 20000)
    corners = np.array([[sx * VEHICLE_LENGTH / 2, sy * VEHICLE_WIDTH / 2] for sx in (-1, 1) for sy in (-1, 1)])
    lateral = d[:, None] + corners[None, :, 0] * np.sin(psi)[:, None] + corners[None, :, 1] * np.cos(psi)[:, None]
    assert lateral.max() <= hi - margin + 1e-12 and lateral.min() >= lo + margin - 1e-12
    # tight: at the heading limit and the corridor's edge a corner touches the margin
    touch = hi - e
    top = touch + VEHICLE_LENGTH / 2 * math.sin(limit) + VEHICLE_WIDTH / 2 * math.cos(limit)
    assert top == pytest.approx(hi - margin)


def test_speed_limit_row_brakes_to_the_limit_and_heading_limit_turns_back():
    """Closed loop on the planning model (Euler, 0.1 s): a vehicle above its limit is braked
    to it; one at the heading limit cannot steer further out."""
    layer = SafetyLayer(DYN, [speed_limit("limit", alpha_default=2.0), frenet_heading_limit("heading", 0.25)],
                        warm_start=False)
    x = torch.tensor([[[0.0, 0.0, 0.25, 10.0, 0.0]]], dtype=D64)
    limit = torch.tensor([[[8.0]]], dtype=D64)
    u_nominal = torch.tensor([[[0.3, 2.0]]], dtype=D64)  # steer further left, speed up
    for _ in range(30):
        u, info = layer.certify(SafetyInputs(x, {}, {}, context={"limit": limit}), u_nominal)
        assert not bool(info.infeasible.any())
        assert float(u[..., 1]) <= 2.0 * (8.0 - float(x[..., 3])) + 1e-9
        x = x + 0.1 * (DYN.f(x) + (DYN.g(x) @ u.unsqueeze(-1)).squeeze(-1))
        assert float(x[..., 2]) <= 0.25 + 1e-6
    assert float(x[..., 3]) == pytest.approx(8.0, abs=0.1)


def test_relaxation_never_softens_a_hard_family():
    """A vehicle boxed in by a neighbour's barrier and the road: the relaxed QP may violate
    the neighbour's (relaxable) row but keeps the hard road row; the compiled and the torch
    paths agree."""
    ellipse = frenet_ellipse_distance("vehicles", 0.5, 0.3, alpha_default=2.0)
    road = corridor("road", index=1, alpha_default=2.0, relaxable=False)
    x = torch.tensor([[[0.0, 0.0, 0.0, 5.0, 0.0]]], dtype=D64)
    # a vehicle alongside, drifting in: only steering away helps, and that would leave the road
    y = torch.tensor([[[[0.0, 2.0, 5.0, -1.0, 4.5, 1.9]]]], dtype=D64)
    edges = torch.tensor([[[-0.2, 0.2]]], dtype=D64)
    inputs = SafetyInputs(x, {"vehicles": y}, {"vehicles": torch.ones(1, 1, 1, dtype=torch.bool)},
                          context={"road": edges})
    results = []
    for method in ("auto", "enumerate"):
        layer = SafetyLayer(DYN, [ellipse, road], warm_start=False, method=method)
        u, info = layer.certify(inputs, torch.zeros(1, 1, 2, dtype=D64))
        assert int(info.status[0, 0]) != QPStatus.OPTIMAL and bool(info.relaxed[0, 0])
        G, h, _ = layer.constraint_rows(inputs, layer.spec.split(layer.spec.default(D64).expand(1, 1, -1)))
        rows = (G[0, 0] @ u[0, 0]) - h[0, 0]
        assert rows[0] > 1e-6  # the neighbour's row is violated (relaxed) ...
        assert (rows[1:] <= 1e-7).all()  # ... the road's rows hold
        results.append(u)
    assert torch.allclose(results[0], results[1], atol=1e-6)
