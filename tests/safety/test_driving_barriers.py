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
    frenet_path_corridor,
    speed_limit,
    superellipse_axes,
)
from hmarl_cbf.safety.class_k import linear
from hmarl_cbf.safety.lie import cbf_rows

D64 = torch.float64
DYN = FrenetBicycle(wheelbase=2.47)


def _states(seed: int, A: int = 40) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    u = lambda *s: torch.rand(*s, generator=g, dtype=D64)  # noqa: E731
    return torch.stack([20 * u(A), 2 * u(A) - 1, 0.6 * u(A) - 0.3, 12 * u(A), 0.3 * (u(A) - 0.5)], -1)


@pytest.mark.parametrize("family", ["speed", "speed_slope", "heading", "heading_offset"])
def test_closed_form_and_compiled_rows_equal_autodiff(family):
    """Rows from the hand derivation, the compiled kernel and autodiff of ``b`` agree; masked
    slots get ``G = 0, h = b = +inf``; other dynamics get no closed form. The speed limit with
    a slope (``y = [v_lim, dv/dp, p_0]``, taken away from the current ``p``) and the heading limit
    with the body's offset from the course (``y = [o]``) included."""
    x = _states(1)
    A = x.shape[0]
    rand = lambda seed, *shape: torch.rand(*shape, generator=torch.Generator().manual_seed(seed), dtype=D64)  # noqa: E731
    if family.startswith("speed"):
        bar, y = speed_limit("limit"), 5 + 10 * rand(2, A, 1)
        if family == "speed_slope":
            y = torch.cat([y, -2 * rand(4, A, 1), x[:, :1] - rand(5, A, 1)], -1)
    else:
        bar, y = frenet_heading_limit("heading", 0.25), None
        if family == "heading_offset":
            y = 0.4 * rand(6, A, 1) - 0.2
    gains = 0.5 + torch.rand(A, bar.n_values, 1, generator=torch.Generator().manual_seed(3), dtype=D64)
    G_a, h_a, b_a = bar.analytic(x, y, x.new_zeros(A, 0), DYN, gains)
    # the heading limit's rate is per metre travelled (α |v| per second), saturated at b = −0.05
    if family.startswith("heading"):
        alphas = [lambda v: gains[..., 0] * x[:, 3:4].abs() * v.clamp(min=-0.05)]
    else:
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
    if family.startswith("speed"):
        assert bar.analytic(x, y, x.new_zeros(A, 0), UnicycleBicycle(), gains) is None
    else:
        with pytest.raises(ValueError, match="needs FrenetBicycle"):
            bar.analytic(x, y, x.new_zeros(A, 0), UnicycleBicycle(), gains)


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


def test_heading_limit_lets_a_vehicle_beyond_it_start_and_steers_it_back_per_metre():
    """Per metre travelled: at rest beyond the limit the rows read ``0 ≤ 0`` (feasible, where a
    per-second rate could not be met by any control); driving off, the heading returns inside
    the limit within about ``recovery``-limited metres, never asking for more steering than
    the bounds give, and the QP stays feasible throughout."""
    limit = 0.25
    layer = SafetyLayer(DYN, [frenet_heading_limit("heading", limit, alpha_default=1.0)], warm_start=False)
    x = torch.tensor([[[0.0, 0.0, 0.4, 0.0, 0.05]]], dtype=D64)  # 0.15 rad beyond, on a left curve
    u_nominal = torch.tensor([[[0.0, 2.0]]], dtype=D64)  # drive off straight
    G, h, b = layer.barriers[0].analytic(x, None, x.new_zeros(1, 1, 0), DYN, torch.ones(1, 1, 2, 1, dtype=D64))
    assert float(b.min()) < 0 and (G == 0).all() and (h >= 0).all()  # at rest: 0 ≤ h
    travelled = 0.0
    for _ in range(80):
        u, info = layer.certify(SafetyInputs(x, {}, {}), u_nominal)
        assert not bool(info.infeasible.any()) and float(u[..., 0].abs()) <= math.tan(DYN.max_steer) + 1e-9
        travelled += 0.1 * float(x[..., 3])
        x = x + 0.1 * (DYN.f(x) + (DYN.g(x) @ u.unsqueeze(-1)).squeeze(-1))
        if float(x[..., 2]) <= limit:
            break
    assert float(x[..., 2]) <= limit + 1e-6 and 0.0 < travelled < 5.0


def test_heading_limit_asks_beyond_its_limit_only_for_steering_the_vehicle_has():
    """A vehicle 1.9 m inside a 5.3 m left curve, heading out of it beyond the limit: there
    the lane turns faster (``κ/(1 − dκ)``) than full steering turns the car, so an uncapped
    return row asks for more than the steering bound and the QP falls back (brake: it would
    stand for good). With the steering bound in the context the row asks for
    ``steer_share`` of it; the vehicle drives on, moves out to where the lane turns less and
    comes back inside the limit, the QP feasible throughout. Compiled rows equal the closed
    form with the cap; rows inside their limit are never capped."""
    limit, w = 0.25, 0.7
    bar = frenet_heading_limit("heading", limit, alpha_default=1.0)
    x0 = torch.tensor([[[0.0, 1.9, -0.35, 1.0, 0.19]]], dtype=D64)
    lb, ub = torch.tensor([[[-w, -8.0]]], dtype=D64), torch.tensor([[[w, 3.0]]], dtype=D64)
    steer = torch.tensor([[[0.0, w]]], dtype=D64)
    outcomes = {}
    for capped in (False, True):
        layer = SafetyLayer(DYN, [bar], warm_start=False)
        x, back = x0.clone(), False
        for _ in range(300):
            ctx = {"heading": steer} if capped else {}
            inputs = SafetyInputs(x, {}, {}, context=ctx, u_lb=lb, u_ub=ub)
            u, info = layer.certify(inputs, torch.tensor([[[0.0, 1.0]]], dtype=D64))
            if bool(info.infeasible.any()):
                break
            x = x + 0.05 * (DYN.f(x) + (DYN.g(x) @ u.unsqueeze(-1)).squeeze(-1))
            x[..., 3] = x[..., 3].clamp(max=2.0)
            if abs(float(x[..., 2])) <= limit + 1e-3:
                back = True
                break
        outcomes[capped] = back
    assert outcomes == {False: False, True: True}
    # compiled = closed form with the cap, on random states with random steering bounds
    xs = _states(7)
    A = xs.shape[0]
    g = torch.Generator().manual_seed(8)
    xs[:, 2] = 1.2 * torch.rand(A, generator=g, dtype=D64) - 0.6  # many rows beyond the limit
    rand = lambda: torch.rand(A, generator=g, dtype=D64)  # noqa: E731
    y = torch.stack([0.4 * rand() - 0.2, 0.3 * rand()], -1)
    gains = 0.5 + torch.rand(A, 2, 1, generator=g, dtype=D64)
    G_a, h_a, b_a = bar.analytic(xs, y, xs.new_zeros(A, 0), DYN, gains)
    G_u, h_u, _ = bar.analytic(xs, y[:, :1], xs.new_zeros(A, 0), DYN, gains)
    floor = -0.8 * xs[:, 3:4].abs() / DYN.wheelbase * y[:, 1:]
    beyond = b_a < 0
    assert torch.equal(h_a[~beyond], h_u[~beyond]) and bool((h_a[beyond] >= floor.expand_as(h_a)[beyond] - 1e-12).all())
    assert bool((h_a != h_u).any())  # some rows beyond the limit were capped
    mask = np.ones((A, 2), dtype=bool)
    G_c, h_c, b_c = bar.compiled(DYN)(xs.numpy(), y.numpy(), None, gains.numpy(), mask)
    assert np.allclose(G_c, G_a.numpy()) and np.allclose(h_c, h_a.numpy()) and np.allclose(b_c, b_a.numpy())


def test_the_speed_limits_slope_stops_a_vehicle_at_its_stop_line():
    """A braking envelope ``v_lim(p) = sqrt(2 a (S − p))`` to a stop at ``S``: with its slope in
    the context the vehicle, braking as the limit falls, stops at ``S``; held constant over
    each step it lags behind the envelope and runs past ``S``."""
    a_brake, S = 3.0, 20.0
    ends = {}
    for with_slope in (True, False):
        layer = SafetyLayer(DYN, [speed_limit("limit", alpha_default=2.0)], warm_start=False)
        x = torch.tensor([[[0.0, 0.0, 0.0, 10.0, 0.0]]], dtype=D64)
        for _ in range(200):
            p, v = float(x[..., 0]), float(x[..., 3])
            v_lim = math.sqrt(2 * a_brake * max(S - p, 0.0))
            slope = -a_brake / v_lim if v_lim > 0 else 0.0
            ctx = [v_lim, slope, p] if with_slope else [v_lim]
            inputs = SafetyInputs(x, {}, {}, context={"limit": torch.tensor([[ctx]], dtype=D64)})
            u, info = layer.certify(inputs, torch.tensor([[[0.0, 1.0]]], dtype=D64))
            x = x + 0.1 * (DYN.f(x) + (DYN.g(x) @ u.unsqueeze(-1)).squeeze(-1))
            x[..., 3] = x[..., 3].clamp(min=0.0)  # a braking vehicle stops, it does not reverse
            if v < 1e-3 and p > 0:
                break
        ends[with_slope] = float(x[..., 0])
    assert ends[True] <= S + 0.3
    assert ends[False] > S + 1.0


def test_frenet_fallback_brakes_and_turns_back_to_the_lane_heading():
    """The emergency control brakes as hard as allowed and turns the heading error away at
    ``ψ̇ = −ψ / τ`` (the kinematic model's ψ̇ under it), in curves and on straights; with no
    heading error it steers with the lane (``ψ̇ = 0``)."""
    x = torch.tensor([[0.0, 0.5, 0.1, 8.0, 0.08], [3.0, -0.2, -0.05, 4.0, -0.1],
                      [1.0, 0.3, 0.12, 12.0, 0.0], [2.0, 0.0, 0.0, 6.0, 0.05]], dtype=D64)
    u = DYN.fallback_control(x)
    assert (u[:, 1] == -DYN.max_brake).all()
    psi_dot = (DYN.f(x) + (DYN.g(x) @ u.unsqueeze(-1)).squeeze(-1))[:, 2]
    assert torch.allclose(psi_dot, -x[:, 2] / DYN.fallback_time, atol=1e-12)
    assert abs(float(psi_dot[3])) < 1e-12


def test_path_corridor_rows_are_the_path_derivatives_of_d():
    """The rows of the corridor along the path: ``d'`` and ``d''`` (per metre of lane) against
    finite differences of the kinematic bicycle's path under the row's steering; the compiled
    kernel equals the closed form; masked rows are empty."""
    x = _states(7)
    A = x.shape[0]
    edges = torch.stack([x[:, 1] - 1.5, x[:, 1] + 1.0], -1)
    bar = frenet_path_corridor("road")
    gains = 0.3 + torch.rand(A, 2, 2, generator=torch.Generator().manual_seed(8), dtype=D64)
    G, h, b = bar.analytic(x, edges, None, DYN, gains)
    assert torch.allclose(b, torch.stack([torch.full((A,), 1.0), torch.full((A,), 1.5)], -1).to(D64))
    omega = 0.4 * torch.rand(A, generator=torch.Generator().manual_seed(9), dtype=D64) - 0.2
    u = torch.stack([omega, torch.zeros(A, dtype=D64)], -1)

    def d_at(dp):  # integrate the model over an arc length dp of the lane (fine Euler steps)
        y = x.clone()
        steps = 2000
        for _ in range(steps):
            rate = DYN.f(y) + (DYN.g(y) @ u.unsqueeze(-1)).squeeze(-1)
            y = y + (dp / steps) * rate / rate[:, :1]  # d/dp = (d/dt) / ṗ
        return y[:, 1]
    e = 0.05
    d_plus, d_minus = d_at(e), d_at(-e)
    d1 = (d_plus - d_minus) / (2 * e)
    d2 = (d_plus - 2 * x[:, 1] + d_minus) / e ** 2
    k1, k2 = gains[..., 0], gains[..., 1]
    # upper row: −b'' ≤ k1 b' + k2 (b' + k1 b) with b = hi − d, i.e. G u − h = d'' + (k1+k2) d' − k1 k2 b
    residual_up = (G[:, 0] * u).sum(-1) - h[:, 0]
    assert torch.allclose(residual_up, d2 + (k1[:, 0] + k2[:, 0]) * d1 - k1[:, 0] * k2[:, 0] * b[:, 0], atol=2e-3)
    residual_lo = (G[:, 1] * u).sum(-1) - h[:, 1]
    assert torch.allclose(residual_lo, -d2 - (k1[:, 1] + k2[:, 1]) * d1 - k1[:, 1] * k2[:, 1] * b[:, 1], atol=2e-3)
    assert (G[..., 1] == 0).all()  # the steering alone
    mask = np.random.default_rng(1).random((A, 2)) < 0.7
    G_c, h_c, b_c = bar.compiled(DYN)(x.numpy(), edges.numpy(), None, gains.numpy(), mask)
    assert np.allclose(G_c[mask], G.numpy()[mask]) and np.allclose(h_c[mask], h.numpy()[mask])
    assert np.allclose(b_c[mask], b.numpy()[mask]) and (h_c[~mask] == math.inf).all()
    with pytest.raises(ValueError, match="needs FrenetBicycle"):
        bar.analytic(x, edges, None, UnicycleBicycle(), gains)
    # outside the corridor the return is asked for at the saturated rate: b = −0.5 counts as −0.1
    outside = torch.stack([x[:, 1] + 0.5, x[:, 1] + 1.0], -1)  # d is 0.5 m below lo
    _, h_out, b_out = bar.analytic(x, outside, None, DYN, gains)
    _, h_in, _ = bar.analytic(x, torch.stack([x[:, 1] + 0.1, x[:, 1] + 1.0], -1), None, DYN, gains)
    assert torch.allclose(b_out[:, 1], torch.full((A,), -0.5, dtype=D64))
    assert torch.allclose(h_out[:, 1], h_in[:, 1])  # −0.5 and −0.1 ask for the same return


def test_a_vehicle_at_its_corridor_edge_heading_out_can_drive_off_along_the_path():
    """At rest at the road corridor's upper edge, heading 0.05 rad outwards: the time-domain
    HOCBF allows no acceleration at all (``a sin ψ ≤ 0``), the corridor along the path drives
    off steering inwards and stays within a few centimetres of the edge."""
    x0 = torch.tensor([[[0.0, 1.0, 0.05, 0.0, 0.0]]], dtype=D64)
    edges = torch.tensor([[[-1.0, 1.0]]], dtype=D64)
    u_nominal = torch.tensor([[[0.0, 2.0]]], dtype=D64)
    time_layer = SafetyLayer(DYN, [corridor("road", index=1, alpha_default=2.0)], warm_start=False)
    u, _ = time_layer.certify(SafetyInputs(x0, {}, {}, context={"road": edges}), u_nominal)
    assert float(u[..., 1]) <= 1e-9  # stuck
    layer = SafetyLayer(DYN, [frenet_path_corridor("road", alpha_default=0.5)], warm_start=False)
    x = x0.clone()
    for _ in range(60):
        u, info = layer.certify(SafetyInputs(x, {}, {}, context={"road": edges}), u_nominal)
        assert not bool(info.infeasible.any())
        x = x + 0.1 * (DYN.f(x) + (DYN.g(x) @ u.unsqueeze(-1)).squeeze(-1))
        # it starts outside the HOCBF's first-order set (b' + k₁b = −0.05 < 0): a few cm past the
        # edge (the same for finer steps), within the road margin
        assert float(x[..., 1]) <= 1.0 + 0.05
    assert float(x[..., 0]) > 5.0 and float(x[..., 3]) > 3.0  # it drove off


@pytest.mark.parametrize("power,across_share", [(4, 0.5), (8, 0.8)])
def test_the_ellipse_barrier_is_negative_only_where_the_bodies_could_touch(power, across_share):
    """``b ≥ 0`` outside the summed-extents rectangle's corner (the curve passes through the
    corner's margins); the booths' fit (``q = 8``, lateral share 0.8) lets a vehicle centred in
    an open booth lane (3.5 m from the booth's lane, 0.25 m off its centre) pass alongside the
    whole booth with ``b > 0``, which the symmetric ``q = 4`` fit does not."""
    bar = frenet_ellipse_distance("booths", 0.5, 0.3, power=power, across_share=across_share)
    # a 10 m × 3.5 m booth and a 4.5 m × 1.9 m vehicle, aligned: summed half extents
    along, across = 5.0 + 2.25, 1.75 + 0.95
    A, C = superellipse_axes(along, across, 0.5, 0.3, power, across_share)
    assert (along / (A - 0.5)) ** power + (across / (C - 0.3)) ** power == pytest.approx(1.0)
    grid = torch.cartesian_prod(torch.linspace(-12, 12, 97, dtype=D64), torch.linspace(-5, 5, 81, dtype=D64))
    x = torch.cat([grid, torch.zeros(len(grid), 3, dtype=D64)], -1)
    y = torch.tensor([0.0, 0.0, 0.0, 0.0, along, across], dtype=D64).expand(len(grid), 1, -1)
    b = bar.fn(x[:, None], y, None)[:, 0]
    touching = (grid[:, 0].abs() <= along) & (grid[:, 1].abs() <= across)
    assert (b[touching] < 0).all()
    passing = torch.stack([torch.linspace(-12, 12, 97, dtype=D64), torch.full((97,), 3.5 - 0.25, dtype=D64)], -1)
    x = torch.cat([passing, torch.zeros(97, 3, dtype=D64)], -1)
    b_pass = bar.fn(x[:, None], y[:97], None)[:, 0]
    assert bool((b_pass > 0).all()) == (power == 8)


@pytest.mark.parametrize("power,across_share,other", [(4, 0.5, "vehicle"), (8, 0.8, "booth")])
def test_a_nonnegative_ellipse_barrier_means_the_rotated_bodies_are_apart(power, across_share, other):
    """Brute force on the simulator's rectangles: over dense random relative poses (both
    headings off the lane), wherever the barrier built from the features' summed half extents
    is ``b ≥ 0`` — with no margins at all — the separating-axis distance between the ego's and
    the other's rectangles is positive."""
    from hmarl_cbf.envs.metadrive.frenet import _extents, rect_separation
    from hmarl_cbf.envs.metadrive.worker import VEHICLE_LENGTH, VEHICLE_WIDTH

    rng = np.random.default_rng(7)
    n = 20000
    length, width, turn = (VEHICLE_LENGTH, VEHICLE_WIDTH, 0.6) if other == "vehicle" else (10.0, 3.5, 0.0)
    ego_head, other_head = rng.uniform(-0.4, 0.4, n), rng.uniform(-turn, turn, n)
    rel = np.stack([rng.uniform(-14, 14, n), rng.uniform(-6, 6, n)], -1)  # other's centre, ego at the origin
    ext = np.array([_extents(ego_head[i], 0.0, other_head[i], length, width, VEHICLE_LENGTH, VEHICLE_WIDTH)
                    for i in range(n)])
    A, C = superellipse_axes(ext[:, 0], ext[:, 1], 0.0, 0.0, power, across_share)
    b = (rel[:, 0] / A) ** power + (rel[:, 1] / C) ** power - 1.0
    sep = rect_separation(np.zeros((n, 2)), ego_head, VEHICLE_LENGTH, VEHICLE_WIDTH, rel, other_head, length, width)
    assert (b >= 0).sum() > n // 4 and (sep < 0).sum() > n // 20  # both sides of the claim sampled
    assert (sep[b >= 0] > 0).all()
