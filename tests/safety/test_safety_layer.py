"""Dynamics, (HO)CBF rows, CLFs and the SafetyLayer's guarantees and infeasibility policy."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from hmarl_cbf.examples.safety_filter import others_of, simulate
from hmarl_cbf.qp import QPStatus
from hmarl_cbf.safety import (
    DoubleIntegrator,
    FrenetBicycle,
    SafetyInputs,
    SafetyLayer,
    UnicycleBicycle,
    agent_distance,
    circle_obstacle,
    corridor,
    frenet_agent_distance,
    state_tracking,
)
from hmarl_cbf.safety.class_k import linear
from hmarl_cbf.safety.lie import cbf_rows

D64 = torch.float64


def test_double_integrator_matches_dgppo_update():
    dyn = DoubleIntegrator()
    x = torch.tensor([[0.3, 0.4, 0.1, -0.2]], dtype=D64)
    u = torch.tensor([[0.5, -1.0]], dtype=D64)
    dt = 0.03
    expected = x + dt * torch.tensor([[0.1, -0.2, 10 * 0.5, 10 * -1.0]], dtype=D64)
    assert torch.allclose(x + dt * dyn.xdot(x, u), expected)


def test_unicycle_bicycle_matches_dgppo_update():
    dyn = UnicycleBicycle()
    th, v = 0.7, 0.3
    x = torch.tensor([[0.2, 0.5, math.cos(th), math.sin(th), v]], dtype=D64)
    u = torch.tensor([[0.4, -0.5]], dtype=D64)
    xdot = dyn.xdot(x, u)[0]
    th_dot = 10 * v * 0.4
    expected = [v * math.cos(th), v * math.sin(th), -math.sin(th) * th_dot, math.cos(th) * th_dot, -5.0]
    assert torch.allclose(xdot, torch.tensor(expected, dtype=D64))


def test_frenet_bicycle_matches_paper_equation():
    dyn = FrenetBicycle(wheelbase=2.5)
    p, d, psi, v, kappa = 3.0, 0.4, 0.1, 8.0, 0.02
    x = torch.tensor([[p, d, psi, v, kappa]], dtype=D64)
    delta, a = 0.05, 1.5
    u = torch.tensor([[math.tan(delta), a]], dtype=D64)
    p_dot = v * math.cos(psi) / (1 - d * kappa)
    expected = [p_dot, v * math.sin(psi), v / 2.5 * math.tan(delta) - kappa * p_dot, a, 0.0]
    assert torch.allclose(dyn.xdot(x, u)[0], torch.tensor(expected, dtype=D64))
    assert torch.allclose(FrenetBicycle.steering_angle(u), torch.tensor([delta], dtype=D64))


def test_hocbf_rows_match_hand_derivation_for_double_integrator():
    dyn = DoubleIntegrator(accel_gain=10.0)
    bar = agent_distance("agents", min_distance=0.1, margin_scale=0.0)
    g = torch.Generator().manual_seed(0)
    x = torch.randn(50, 4, generator=g, dtype=D64)
    y = torch.randn(50, 4, generator=g, dtype=D64)
    a1, a2 = 2.0, 3.0
    G, h, b = cbf_rows(lambda a, o: bar.fn(a, o, torch.zeros(50, 1, dtype=D64)), x, y, dyn, bar.drift, 2,
                       [lambda v: linear(v, a1), lambda v: linear(v, a2)])
    dp, dv = x[:, :2] - y[:, :2], x[:, 2:] - y[:, 2:]
    b_ref = (dp * dp).sum(-1) - 0.01
    bdot = 2 * (dp * dv).sum(-1)
    psi1 = bdot + a1 * b_ref
    lf_psi1 = 2 * (dv * dv).sum(-1) + a1 * bdot
    assert torch.allclose(b, b_ref)
    assert torch.allclose(G, -2 * 10.0 * dp)
    assert torch.allclose(h, lf_psi1 + a2 * psi1)


def test_frenet_agent_barrier_matches_paper_cbf_constraint():
    dyn = FrenetBicycle()
    bar = frenet_agent_distance("vehicles", base_radius=5.0)
    x = torch.tensor([[0.0, 0.3, 0.05, 10.0, 0.01]], dtype=D64)
    y = torch.tensor([[12.0, 3.5, 8.0, 0.2]], dtype=D64)  # neighbour p, d, ṗ, ḋ
    phi_r, alpha = 0.4, 1.5
    shape = torch.tensor([[phi_r]], dtype=D64)
    G, h, b = cbf_rows(lambda a, o: bar.fn(a, o, shape), x, y, dyn, bar.drift, 1,
                       [lambda v: linear(v, alpha)])
    p, d, psi, v, kappa = x[0].tolist()
    pj, dj, pj_dot, dj_dot = y[0].tolist()
    r = 5.0 + phi_r * v
    lf = 2 * (p - pj) * (v * math.cos(psi) / (1 - d * kappa) - pj_dot) + 2 * (d - dj) * (
        v * math.sin(psi) - dj_dot)
    lg_a = -2 * r * phi_r  # d/dt of −r(v)² through v̇ = a
    bval = (p - pj) ** 2 + (d - dj) ** 2 - r**2
    assert math.isclose(b.item(), bval, rel_tol=1e-12)
    assert torch.allclose(G, torch.tensor([[0.0, -lg_a]], dtype=D64))
    assert math.isclose(h.item(), lf + alpha * bval, rel_tol=1e-12)


def _lidar_like_layer(**kwargs):
    dyn = DoubleIntegrator()
    barriers = [
        agent_distance("agents", min_distance=0.1, alpha_default=3.0),
        circle_obstacle("obstacles", agent_radius=0.05, alpha_default=3.0),
        corridor("arena_x", index=0, lower=0.0, upper=1.5),
        corridor("arena_y", index=1, lower=0.0, upper=1.5),
    ]
    return SafetyLayer(dyn, barriers, [state_tracking("velocity", (2, 3))], phi_max=10.0, **kwargs)


def _random_inputs(B, N, seed, dtype=D64):
    g = torch.Generator().manual_seed(seed)
    pos = 0.2 + 1.1 * torch.rand(B, N, 2, generator=g, dtype=dtype)
    vel = 0.3 * torch.randn(B, N, 2, generator=g, dtype=dtype)
    x = torch.cat([pos, vel], -1)
    others, mask = others_of(x)
    obst = torch.cat([0.2 + 1.1 * torch.rand(B, N, 2, 2, generator=g, dtype=dtype),
                      torch.full((B, N, 2, 1), 0.05, dtype=dtype)], -1)
    target = 0.5 * torch.randn(B, N, 2, generator=g, dtype=dtype)
    return SafetyInputs(x=x, others={"agents": others, "obstacles": obst},
                        masks={"agents": mask, "obstacles": torch.ones(B, N, 2, dtype=torch.bool)},
                        targets={"velocity": target})


def test_controls_satisfy_every_cbf_row_when_feasible():
    layer = _lidar_like_layer()
    inputs = _random_inputs(32, 5, seed=1)
    raw = 3.0 * torch.randn(32, 5, layer.spec.dim, generator=torch.Generator().manual_seed(2), dtype=D64)
    phi = layer.spec.squash(raw)
    u, info = layer(inputs, phi)
    assert torch.isfinite(u).all() and u.shape == (32, 5, 2)
    assert (u.abs() <= 1.0 + 1e-9).all()
    G, h, _ = layer.constraint_rows(inputs, layer.spec.split(phi))
    resid = (G @ u.unsqueeze(-1)).squeeze(-1) - h  # must be ≤ 0
    ok = info.status == QPStatus.OPTIMAL
    assert ok.float().mean() > 0.5
    assert resid[ok].max() < 1e-7
    # infeasible agents were relaxed: violation bounded by the relaxation σ
    bad = ~ok
    if bad.any():
        assert info.relaxed[bad].all()
        assert (resid[bad] <= info.relaxation[bad].unsqueeze(-1) + 1e-6).all()


def test_the_relaxation_by_value_softens_rows_in_proportion_to_their_barrier_value():
    """``relax_by_value``: every row divided by ``1 + b``, so the hard QPs (and their solutions)
    are the same, and an infeasible QP's relaxed row ``k`` is violated by at most ``(1 + b_k) σ``:
    the rows nearest their boundary give way least. On the compiled path and the torch path."""
    inputs = _random_inputs(64, 5, seed=1)
    spec = _lidar_like_layer().spec
    phi = spec.squash(3.0 * torch.randn(64, 5, spec.dim, generator=torch.Generator().manual_seed(2), dtype=D64))
    for method in ("auto", "active_set"):
        plain, by_value = _lidar_like_layer(method=method), _lidar_like_layer(method=method, relax_by_value=True)
        u0, i0 = plain(inputs, phi)
        u1, i1 = by_value(inputs, phi)
        ok = i0.status == QPStatus.OPTIMAL
        assert torch.equal(ok, i1.status == QPStatus.OPTIMAL) and ok.any() and (~ok).any()
        assert (u0 - u1)[ok].abs().max() < 1e-7  # the same hard QPs
        G, h, _ = plain.constraint_rows(inputs, plain.spec.split(phi))
        resid = (G @ u1.unsqueeze(-1)).squeeze(-1) - h
        b = torch.cat([i1.barrier_values[k] for k in ("agents", "obstacles")], -1)  # the relaxable rows, in order
        K = b.shape[-1]
        bad = ~ok
        assert i1.relaxed[bad].all()
        w = 1.0 + b.clamp(min=0.0).where(torch.isfinite(b), torch.zeros_like(b))
        assert (resid[..., :K][bad] <= w[bad] * i1.relaxation[bad].unsqueeze(-1) + 1e-6).all()
        # the row nearest its boundary is violated less than with one shared slack
        near = b.where(torch.isfinite(b), torch.full_like(b, torch.inf)).argmin(-1, keepdim=True)
        resid0 = (G @ u0.unsqueeze(-1)).squeeze(-1) - h
        worse0 = resid0[..., :K].gather(-1, near).squeeze(-1)[bad]
        worse1 = resid[..., :K].gather(-1, near).squeeze(-1)[bad]
        assert worse1.clamp(min=0).sum() < worse0.clamp(min=0).sum(), method


def test_parameters_stay_in_range_and_gradients_reach_them():
    layer = _lidar_like_layer()
    inputs = _random_inputs(8, 4, seed=3)
    raw = torch.tensor([-1e4, 1e4, 0.0], dtype=D64).repeat(layer.spec.dim)[: layer.spec.dim]
    phi_extreme = layer.spec.squash(raw)
    assert (phi_extreme > 0).all() and (phi_extreme <= layer.spec.phi_max).all()
    raw = torch.zeros(8, 4, layer.spec.dim, dtype=D64, requires_grad=True)
    u, info = layer(inputs, layer.spec.squash(raw))
    (u * torch.randn_like(u)).sum().backward()
    assert torch.isfinite(raw.grad).all()
    assert raw.grad.abs().sum() > 0
    names = layer.spec.slices()
    assert raw.grad[..., names["H"]].abs().sum() > 0


def test_default_parameters_round_trip_through_squash():
    layer = _lidar_like_layer()
    phi = layer.spec.default(D64)
    assert torch.allclose(layer.spec.squash(layer.spec.unsquash(phi)), phi, atol=1e-9)
    with pytest.raises(ValueError, match="expected"):
        layer.spec.split(torch.zeros(3))


def test_certify_keeps_safe_nominal_controls_and_filters_unsafe_ones():
    layer = SafetyLayer(DoubleIntegrator(), [agent_distance("agents", min_distance=0.1)])
    # far apart: the nominal control is already safe and must come back unchanged
    x = torch.tensor([[[0.0, 0.0, 0.0, 0.0], [1.0, 1.0, 0.0, 0.0]]], dtype=D64)
    others, mask = others_of(x)
    inputs = SafetyInputs(x=x, others={"agents": others}, masks={"agents": mask})
    u_nom = torch.tensor([[[-0.3, 0.2], [0.1, 0.5]]], dtype=D64)  # moving apart
    u, info = layer.certify(inputs, u_nom)
    assert torch.allclose(u, u_nom, atol=1e-12)
    # closing head-on (inside the HOCBF's safe set ψ₁ ≥ 0): the filter must brake both
    layer = SafetyLayer(DoubleIntegrator(), [agent_distance("agents", 0.1, alpha_default=10.0)])
    x = torch.tensor([[[0.0, 0.0, 0.4, 0.0], [0.3, 0.0, -0.4, 0.0]]], dtype=D64)
    others, mask = others_of(x)
    inputs = SafetyInputs(x=x, others={"agents": others}, masks={"agents": mask})
    u, info = layer.certify(inputs, torch.zeros(1, 2, 2, dtype=D64))
    assert u[0, 0, 0] < -0.05 and u[0, 1, 0] > 0.05 and not info.infeasible.any()


def test_infeasible_qp_is_relaxed_and_nan_features_fall_back():
    layer = SafetyLayer(DoubleIntegrator(u_max=0.01), [agent_distance("agents", min_distance=0.1)])
    # two agents closing too fast for the tiny control bound: no control satisfies the HOCBF
    # (2s² − 4ds + b < −|L_g ψ₁| u_max with distance d = 1, closing speed s = 1)
    x = torch.tensor([[[0.0, 0.0, 0.5, 0.0], [1.0, 0.0, -0.5, 0.0], [3.0, 3.0, 0.0, 0.0]]], dtype=D64)
    x = x.repeat(2, 1, 1)
    x[1, 2, 0] = torch.nan  # a broken sensor reading for one agent
    x[1, 2, 3] = torch.nan  # (its velocity too: the braking fallback itself is undefined)
    others, mask = others_of(x)
    others[1], mask[1] = others[0], mask[0]  # the others see the clean data
    inputs = SafetyInputs(x=x, others={"agents": others}, masks={"agents": mask})
    u, info = layer.certify(inputs, torch.zeros(2, 3, 2, dtype=D64))
    assert torch.isfinite(u).all() and (u.abs() <= 0.01 + 1e-12).all()
    assert info.infeasible[0, :2].all() and info.relaxed[0, :2].all()
    assert (info.relaxation[0, :2] > 0).all()
    assert info.fallback[1, 2] and not info.fallback[0].any()
    assert info.status[1, 2] == QPStatus.NUMERICAL
    # the relaxed control still brakes as hard as allowed
    assert torch.allclose(u[0, 0, 0], torch.tensor(-0.01, dtype=D64))
    s = info.summary()
    assert s["qp_infeasible_rate"] > 0 and s["qp_fallback_rate"] > 0 and math.isfinite(s["min_barrier"])


def test_clf_drives_the_state_towards_the_target():
    layer = SafetyLayer(DoubleIntegrator(), [], [state_tracking("velocity", (2, 3), rate_default=5.0,
                                                                 slack_weight_default=10.0)])
    x = torch.tensor([[[0.5, 0.5, 0.0, 0.0]]], dtype=D64)
    target = torch.tensor([[[0.3, -0.2]]], dtype=D64)
    inputs = SafetyInputs(x=x, targets={"velocity": target})
    for _ in range(60):
        u, info = layer(inputs, layer.spec.default(D64))
        x = x + 0.03 * layer.dynamics.xdot(x, u)
        inputs = SafetyInputs(x=x, targets={"velocity": target})
    assert (x[0, 0, 2:] - target[0, 0]).norm() < 0.02


def test_missing_features_raise_clear_errors():
    layer = _lidar_like_layer()
    inputs = _random_inputs(2, 3, seed=0)
    del inputs.others["obstacles"]
    with pytest.raises(KeyError, match="obstacles"):
        layer(inputs, layer.spec.default(D64))
    with pytest.raises(ValueError, match="unique"):
        SafetyLayer(DoubleIntegrator(), [agent_distance("a", 0.1), agent_distance("a", 0.1)])


def test_float32_and_closed_loop_safety_of_the_filter_example():
    result = simulate(n_agents=4, steps=80, filtered=True)
    assert not result["collided"] and result["qp_fallback_count"] == 0
    assert simulate(n_agents=4, steps=80, filtered=False)["collided"]
    layer = _lidar_like_layer()
    inputs = _random_inputs(4, 3, seed=5, dtype=torch.float32)
    u, _ = layer(inputs, layer.spec.default(torch.float32))
    assert u.dtype == torch.float32 and torch.isfinite(u).all()


@pytest.mark.parametrize("family", ["agents", "obstacles"])
def test_closed_form_rows_equal_autodiff_rows_and_gradients(family):
    layer = _lidar_like_layer()
    bar = next(b for b in layer.barriers if b.name == family)
    assert bar.analytic is not None
    inputs = _random_inputs(4, 3, seed=7)
    y = inputs.others[family]
    x = inputs.x.unsqueeze(2).expand(*y.shape[:3], 4)
    g = torch.Generator().manual_seed(1)
    shape = torch.rand(*y.shape[:3], 1, generator=g, dtype=D64, requires_grad=True)
    gains = (0.5 + torch.rand(*y.shape[:3], 2, generator=g, dtype=D64)).requires_grad_(True)
    G_a, h_a, b_a = bar.analytic(x, y, shape, layer.dynamics, gains)
    alphas = [lambda v, k=k: linear(v, gains[..., k]) for k in range(2)]
    G_d, h_d, b_d = cbf_rows(lambda a, o: bar.fn(a, o, shape), x, y, layer.dynamics, bar.drift, 2, alphas)
    for a, d in ((G_a, G_d), (h_a, h_d), (b_a, b_d)):
        assert torch.allclose(a, d, rtol=1e-10, atol=1e-12)
    ga = torch.autograd.grad(h_a.sum(), (shape, gains))
    gd = torch.autograd.grad(h_d.sum(), (shape, gains))
    for a, d in zip(ga, gd, strict=True):
        assert torch.allclose(a, d, rtol=1e-10, atol=1e-12)
    # not applicable to other dynamics: the layer falls back to autodiff
    assert bar.analytic(x, y, shape, UnicycleBicycle(), gains) is None


def _analytic_vs_autodiff(bar, x, y, dyn, n_values_shape, other=None):
    g = torch.Generator().manual_seed(3)
    shape = torch.rand(*n_values_shape, bar.n_shape_params, generator=g, dtype=D64)
    gains = 0.5 + torch.rand(*n_values_shape, bar.relative_degree, generator=g, dtype=D64)
    G_a, h_a, b_a = bar.analytic(x, y, shape, dyn, gains)
    alphas = [lambda v, k=k: linear(v, gains[..., k]) for k in range(bar.relative_degree)]
    G_d, h_d, b_d = cbf_rows(lambda a, o: bar.fn(a, o, shape), x, y, dyn, bar.drift, bar.relative_degree, alphas)
    for a, d in ((G_a, G_d), (h_a, h_d), (b_a, b_d)):
        assert torch.allclose(a, d, rtol=1e-10, atol=1e-12)
    if other is not False:  # not applicable to `other` dynamics: the layer falls back to autodiff
        assert bar.analytic(x, y, shape, other or UnicycleBicycle(), gains) is None


def test_closed_form_bicycle_rows_equal_autodiff():
    from hmarl_cbf.safety import bicycle_agent_distance, halfspace

    g = torch.Generator().manual_seed(5)
    th = 2 * math.pi * torch.rand(3, 4, 5, generator=g, dtype=D64)
    x = torch.stack([torch.rand(3, 4, 5, generator=g, dtype=D64), torch.rand(3, 4, 5, generator=g, dtype=D64),
                     torch.cos(th), torch.sin(th), torch.rand(3, 4, 5, generator=g, dtype=D64) - 0.5], -1)
    th2 = 2 * math.pi * torch.rand(3, 4, 5, generator=g, dtype=D64)
    y_agent = torch.stack([torch.rand(3, 4, 5, generator=g, dtype=D64), torch.rand(3, 4, 5, generator=g, dtype=D64),
                           torch.cos(th2), torch.sin(th2), torch.rand(3, 4, 5, generator=g, dtype=D64) - 0.5], -1)
    angle = 2 * math.pi * torch.rand(3, 4, 5, generator=g, dtype=D64)
    y_plane = torch.stack([torch.cos(angle), torch.sin(angle), torch.rand(3, 4, 5, generator=g, dtype=D64)], -1)
    dyn, frenet = UnicycleBicycle(), FrenetBicycle()
    _analytic_vs_autodiff(bicycle_agent_distance("agents", 0.1), x, y_agent, dyn, (3, 4, 5), other=frenet)
    _analytic_vs_autodiff(halfspace("obstacles", 0.05), x, y_plane, dyn, (3, 4, 5), other=frenet)
    for index in (0, 1):
        _analytic_vs_autodiff(corridor("wall", index, 0.0, 1.5), x[:, :, 0], None, dyn, (3, 4, 1),
                              other=FrenetBicycle() if index == 0 else False)


def test_closed_form_frenet_rows_equal_autodiff():
    """The driving suite's rows (vehicle ellipse HOCBF, road-edge HOCBF, both CLFs)
    in closed form equal the autodiff ones for random Frenet states, curved lanes included."""
    from hmarl_cbf.safety import frenet_ellipse_distance, lateral_heading_tracking
    from hmarl_cbf.safety.lie import clf_rows

    g = torch.Generator().manual_seed(5)
    u = lambda *s: torch.rand(*s, generator=g, dtype=D64)  # noqa: E731
    x = torch.stack([20 * u(3, 4, 5), 3 * u(3, 4, 5) - 1.5, u(3, 4, 5) - 0.5, 15 * u(3, 4, 5),
                     0.05 * (u(3, 4, 5) - 0.5)], -1)
    y = torch.stack([20 * u(3, 4, 5), 6 * u(3, 4, 5) - 3, 10 * u(3, 4, 5), u(3, 4, 5) - 0.5,
                     2 + u(3, 4, 5), 1 + u(3, 4, 5)], -1)
    dyn = FrenetBicycle(wheelbase=2.47)
    _analytic_vs_autodiff(frenet_ellipse_distance("vehicles", 1.0, 0.3), x, y, dyn, (3, 4, 5), other=UnicycleBicycle())
    _analytic_vs_autodiff(frenet_ellipse_distance("booths", 1.0, 0.3, power=8, across_share=0.8), x, y, dyn, (3, 4, 5),
                          other=UnicycleBicycle())
    edges = torch.stack([-3 - u(3, 4), 3 + u(3, 4)], -1)
    _analytic_vs_autodiff(corridor("road", 1), x[:, :, 0], edges, dyn, (3, 4, 1), other=False)
    target = u(3, 4, 5, 1)
    with_gain = torch.cat([4 * target - 2, 0.05 + 0.3 * u(3, 4, 5, 1)], -1)  # [d_T, k] per agent
    with_scale = torch.cat([with_gain, 0.2 + u(3, 4, 5, 1)], -1)  # [d_T, k, σ] per agent
    for clf, tgt in ((state_tracking("speed", (3,)), target), (lateral_heading_tracking("heading"), target),
                     (lateral_heading_tracking("heading", gain_in_target=True, scale=0.3), with_gain),
                     (lateral_heading_tracking("heading", gain_in_target=True, scale_in_target=True), with_scale)):
        closed = clf_rows(clf.fn, x, tgt, dyn, lambda v: 2 * v, clf.grad)
        auto = clf_rows(clf.fn, x, tgt, dyn, lambda v: 2 * v)
        for a, d in zip(closed, auto, strict=True):
            assert torch.allclose(a, d, rtol=1e-10, atol=1e-12)


def test_closed_form_rows_of_half_planes_and_walls_equal_autodiff():
    from hmarl_cbf.safety import halfspace

    g = torch.Generator().manual_seed(0)
    x = torch.cat([torch.rand(3, 4, 5, 2, generator=g, dtype=D64), 0.3 * torch.randn(3, 4, 5, 2, generator=g,
                                                                                     dtype=D64)], -1)
    angle = 2 * math.pi * torch.rand(3, 4, 5, generator=g, dtype=D64)
    y = torch.stack([torch.cos(angle), torch.sin(angle), torch.rand(3, 4, 5, generator=g, dtype=D64)], -1)
    _analytic_vs_autodiff(halfspace("obstacles", 0.05), x, y, DoubleIntegrator(), (3, 4, 5), other=FrenetBicycle())
    xs = x[:, :, 0]
    for index in (0, 1):
        _analytic_vs_autodiff(corridor("wall", index, 0.0, 1.5), xs, None, DoubleIntegrator(), (3, 4, 1),
                              other=FrenetBicycle() if index == 0 else False)


def test_walls_folded_into_bounds_give_the_same_controls_as_wall_rows():
    inputs = _random_inputs(16, 5, seed=9)
    rows = _lidar_like_layer()
    folded = SafetyLayer(DoubleIntegrator(), [
        agent_distance("agents", min_distance=0.1, alpha_default=3.0),
        circle_obstacle("obstacles", agent_radius=0.05, alpha_default=3.0),
        corridor("arena_x", index=0, lower=0.0, upper=1.5, as_bounds=True),
        corridor("arena_y", index=1, lower=0.0, upper=1.5, as_bounds=True),
    ], [state_tracking("velocity", (2, 3))], phi_max=10.0)
    raw = torch.randn(16, 5, rows.spec.dim, generator=torch.Generator().manual_seed(4), dtype=D64)
    phi = rows.spec.squash(raw).requires_grad_(True)
    u_r, info_r = rows(inputs, phi)
    u_f, info_f = folded(inputs, phi)
    ok = info_r.status == QPStatus.OPTIMAL
    assert ok.float().mean() > 0.5 and torch.equal(ok, info_f.status == QPStatus.OPTIMAL)
    assert (u_r - u_f)[ok].abs().max() < 1e-9
    w = torch.randn_like(u_r)
    g_r = torch.autograd.grad((u_r * w)[ok].sum(), phi)[0]
    g_f = torch.autograd.grad((u_f * w)[ok].sum(), phi)[0]
    assert (g_r - g_f).abs().max() < 1e-7
    bicycle = SafetyLayer(UnicycleBicycle(), [corridor("arena_x", 0, 0.0, 1.5, as_bounds=True)])
    with pytest.raises(ValueError, match="several controls"):
        bicycle(SafetyInputs(x=torch.tensor([[[0.5, 0.5, 0.6, 0.8, 0.3]]], dtype=D64)), bicycle.spec.default(D64))


def test_reciprocal_share_halves_the_right_hand_side():
    inputs = _random_inputs(4, 3, seed=2)
    full = SafetyLayer(DoubleIntegrator(), [agent_distance("agents", 0.1)])
    half = SafetyLayer(DoubleIntegrator(), [agent_distance("agents", 0.1, share=0.5)])
    phi = full.spec.default(D64)
    G1, h1, _ = full.constraint_rows(inputs, full.spec.split(phi.expand(4, 3, -1)))
    G2, h2, _ = half.constraint_rows(inputs, half.spec.split(phi.expand(4, 3, -1)))
    fin = torch.isfinite(h1)
    assert torch.equal(G1, G2) and torch.allclose(h2[fin], 0.5 * h1[fin])
    with pytest.raises(ValueError, match="share"):
        agent_distance("agents", 0.1, share=0.0)


def test_fixed_orders_and_shapes_are_not_parameters_and_use_their_defaults():
    inputs = _random_inputs(4, 3, seed=6)
    fixed = SafetyLayer(DoubleIntegrator(), [agent_distance("agents", 0.1, alpha_default=6.0, learned_orders=(1,),
                                                            learn_shape=False, margin_default=0.5)])
    full = SafetyLayer(DoubleIntegrator(), [agent_distance("agents", 0.1, alpha_default=6.0, margin_default=0.5)])
    assert [e[0] for e in fixed.spec.entries] == ["H", "F", "cbf/agents/alpha"]
    assert fixed.spec.dim == full.spec.dim - 2
    # φ sets only k2: with k2 = 3 the rows equal the fully learned layer's with (k1, k2, shape) = (6, 3, 0.5)
    p_fixed = fixed.spec.default(D64).clone()
    p_fixed[-1] = 3.0
    p_full = full.spec.default(D64).clone()
    sl = full.spec.slices()["cbf/agents/alpha"]
    p_full[sl] = torch.tensor([6.0, 3.0], dtype=D64)
    G1, h1, _ = fixed.constraint_rows(inputs, fixed.spec.split(p_fixed.expand(4, 3, -1)))
    G2, h2, _ = full.constraint_rows(inputs, full.spec.split(p_full.expand(4, 3, -1)))
    fin = torch.isfinite(h1)
    assert torch.equal(G1, G2) and torch.allclose(h1[fin], h2[fin])
    with pytest.raises(ValueError, match="learned_orders"):
        agent_distance("agents", 0.1, learned_orders=(2,))


def test_discrete_time_distance_rows_keep_the_hocbf_invariant_for_the_euler_step():
    """Rows with ``dt``: if both agents satisfy their half with equality, ψ' = (1 − k₂dt) ψ exactly."""
    dt, g, k1, k2, R = 0.03, 10.0, 6.0, 4.0, 0.1
    dyn = DoubleIntegrator(dt=dt)
    gen = torch.Generator().manual_seed(0)
    for _ in range(20):
        pos, vel = torch.rand(2, 2, generator=gen, dtype=D64), 0.5 * torch.randn(2, 2, generator=gen, dtype=D64)
        x = torch.cat([pos, vel], -1)
        rows = []
        for i, j in ((0, 1), (1, 0)):
            bar = agent_distance("agents", R, share=0.5, margin_default=0.0)
            G, h, _ = bar.analytic(x[i], x[j], torch.zeros(1, dtype=D64), dyn, torch.tensor([k1, k2], dtype=D64))
            h = 0.5 * h
            rows.append((G, h))
        # each agent takes its half with equality along its row direction
        u = [h / (G @ G) * G for G, h in rows]
        x1 = x.clone()
        for i in range(2):
            x1[i, :2] = x[i, :2] + dt * x[i, 2:]
            x1[i, 2:] = x[i, 2:] + dt * g * u[i]

        def psi(s):
            dp, dv = s[0, :2] - s[1, :2], s[0, 2:] - s[1, 2:]
            return 2 * (dp @ dv) + k1 * ((dp @ dp) - R * R)

        assert float(psi(x1)) == pytest.approx((1 - k2 * dt) * float(psi(x)), abs=1e-10)


def _driving_layer_and_inputs(seed=0, B=3, N=6, **layer_kw):
    """A MetaDrive-like layer (two ellipse families, road edges, speed and heading CLFs) on
    random Frenet inputs, float64."""
    from hmarl_cbf.safety import frenet_ellipse_distance, lateral_heading_tracking

    g = torch.Generator().manual_seed(seed)
    u = lambda *s: torch.rand(*s, generator=g, dtype=D64)  # noqa: E731
    x = torch.stack([20 * u(B, N), 2 * u(B, N) - 1, 0.4 * u(B, N) - 0.2, 12 * u(B, N), 0.02 * (u(B, N) - 0.5)], -1)

    def objects(K):  # 7–15 m ahead or behind along the lane, anywhere across it, at about the ego's speed
        ahead = torch.where(u(B, N, K) < 0.5, -1.0, 1.0)
        p = x[..., :1] + ahead * (7 + 8 * u(B, N, K))
        return torch.stack([p, 7 * u(B, N, K) - 3.5, x[..., 3:4] + 4 * u(B, N, K) - 2, 0.4 * u(B, N, K) - 0.2,
                            4 + u(B, N, K), 1.8 + 0.2 * u(B, N, K)], -1)

    others = {"vehicles": objects(4), "obstacles": objects(2)}
    masks = {"vehicles": u(B, N, 4) < 0.8, "obstacles": u(B, N, 2) < 0.6, "road": torch.ones(B, N, 2, dtype=torch.bool)}
    edges = torch.stack([-4 - u(B, N), 4 + u(B, N)], -1)
    targets = {"speed": 15 * u(B, N, 1), "heading": 2 * u(B, N, 1) - 1}
    dyn = FrenetBicycle(wheelbase=2.47)
    barriers = [frenet_ellipse_distance("vehicles", 1.0, 0.3, alpha_default=2.0),
                frenet_ellipse_distance("obstacles", 1.0, 0.3, alpha_default=3.0),
                corridor("road", index=1, learned_orders=(1,))]
    clfs = [state_tracking("speed", (3,), slack_weight_default=8.0),
            lateral_heading_tracking("heading", slack_weight_default=8.0)]
    layer = SafetyLayer(dyn, barriers, clfs, **layer_kw)
    inputs = SafetyInputs(x, others, masks, context={"road": edges}, targets=targets)
    phi = layer.spec.squash(torch.randn(B, N, layer.spec.dim, generator=g, dtype=D64))
    return layer, inputs, phi


def test_eliminated_clf_slacks_give_the_same_controls_and_gradients(monkeypatch):
    """Four two-variable QPs per agent (one per CLF activity pattern) solve the QP over
    [u, e] exactly: same controls, slacks, statuses and parameter gradients. (Elimination runs
    where the torch methods solve; on the CPU "auto" keeps the compiled solver's joint QP.)"""
    from hmarl_cbf.safety import layer as layer_module

    calls = []
    real = layer_module.solve_slacks_eliminated
    monkeypatch.setattr(layer_module, "solve_slacks_eliminated", lambda *a: calls.append(1) or real(*a))
    outs = []
    for eliminate in (False, True):
        layer, inputs, phi = _driving_layer_and_inputs(eliminate_slacks=eliminate, warm_start=False,
                                                       method="enumerate")
        phi = phi.detach().requires_grad_(True)
        u, info = layer(inputs, phi)
        (grad,) = torch.autograd.grad((u * torch.linspace(-1, 1, u.numel(), dtype=D64).view_as(u)).sum(), phi)
        outs.append((u, info, grad))
    (u0, i0, g0), (u1, i1, g1) = outs
    assert len(calls) == 1  # the eliminated path ran for the second layer only
    layer, inputs, phi = _driving_layer_and_inputs(eliminate_slacks=True, warm_start=False)
    layer(inputs, phi.detach().requires_grad_(True))
    assert len(calls) == 1  # "auto" on the CPU: the joint QP
    assert torch.equal(i0.status, i1.status) and (i0.status == QPStatus.OPTIMAL).float().mean() > 0.5
    assert (u0 - u1).abs().max() < 1e-9 and (i0.clf_slack - i1.clf_slack).abs().max() < 1e-8
    assert (i0.clf_slack > 1e-6).any()  # some CLF is active, so the patterns matter
    assert (g0 - g1).abs().max() < 1e-7 * (1 + g0.abs().max())


def test_fused_barrier_families_give_the_same_rows():
    """Adjacent families with one fuse key are evaluated in one call: same rows and values."""
    import dataclasses

    layer, inputs, phi = _driving_layer_and_inputs()
    assert [len(g) for g in layer.assembly.groups] == [2, 1]
    separate = SafetyLayer(layer.dynamics, [dataclasses.replace(b, fuse_key=None) for b in layer.barriers], layer.clfs)
    assert [len(g) for g in separate.assembly.groups] == [1, 1, 1]
    p = layer.spec.split(phi)
    G0, h0, v0 = layer.constraint_rows(inputs, p)
    G1, h1, v1 = separate.constraint_rows(inputs, p)
    assert torch.equal(G0, G1) and torch.equal(h0, h1)
    assert v0.keys() == v1.keys() and all(torch.equal(v0[k], v1[k]) for k in v0)


def test_slack_elimination_needs_two_controls():
    from hmarl_cbf.safety.dynamics import ControlAffineDynamics

    class Scalar(ControlAffineDynamics):  # ẋ = u
        state_dim, control_dim = 1, 1

    with pytest.raises(ValueError, match="eliminate_slacks needs two controls.*Scalar has 1"):
        SafetyLayer(Scalar(), [], [state_tracking("speed", (0,))], eliminate_slacks=True)
    SafetyLayer(Scalar(), [], [state_tracking("speed", (0,))])  # the joint QP is fine


def test_rollout_path_gives_the_same_controls_as_the_differentiable_path():
    """Without gradients the layer solves its joint QP with the compiled active-set solver
    (rollouts); it returns what the torch path returns: controls, statuses, slacks, relaxed
    and fallback flags (some agents are squeezed until their hard QP is infeasible)."""
    layer, inputs, phi = _driving_layer_and_inputs(seed=3, B=4, N=8, warm_start=False)
    inputs.others["vehicles"][:, ::3, :, 0] = inputs.x[:, ::3, None, 0] + 6.0  # right ahead, slower
    inputs.others["vehicles"][:, ::3, :, 1] = inputs.x[:, ::3, None, 1]
    inputs.others["vehicles"][:, ::3, :, 2] = 0.0
    torch_path = SafetyLayer(layer.dynamics, layer.barriers, layer.clfs, method="enumerate", warm_start=False)
    with torch.no_grad():
        u0, i0 = torch_path(inputs, phi)
        u1, i1 = layer(inputs, phi)
    assert i0.infeasible.any() and (i0.status == QPStatus.OPTIMAL).any()
    assert torch.equal(i0.status, i1.status) and torch.equal(i0.relaxed, i1.relaxed)
    assert torch.equal(i0.fallback, i1.fallback)
    assert (u0 - u1).abs().max() < 1e-7 and (i0.clf_slack - i1.clf_slack).abs().max() < 1e-6
    assert (i0.relaxation - i1.relaxation).abs().max() < 1e-6
    assert torch.equal(i0.min_barrier, i1.min_barrier) or (i0.min_barrier - i1.min_barrier).abs().max() < 1e-9
    assert i0.barrier_values.keys() == i1.barrier_values.keys()
    assert all((i0.barrier_values[k] - i1.barrier_values[k]).abs().nan_to_num().max() < 1e-9 for k in i0.barrier_values)


def test_the_objective_is_centred_on_the_nominal_control_u_ref():
    """``u_ref`` shifts the quadratic cost's centre (``F − H u_ref``): with nothing binding the
    QP returns ``u_ref`` itself, with the default (no ``u_ref``) zero controls; the compiled
    rollout path and the differentiable path agree, with and without constraints binding."""
    layer, inputs, phi = _driving_layer_and_inputs(seed=5, B=2, N=6, warm_start=False)
    bare = SafetyLayer(layer.dynamics, [], [], warm_start=False)
    g = torch.Generator().manual_seed(6)
    u_ref = torch.stack([0.4 * torch.rand(2, 6, generator=g, dtype=D64) - 0.2,
                         2 * torch.rand(2, 6, generator=g, dtype=D64) - 1], -1)
    phi_bare = bare.spec.default(D64)
    with torch.no_grad():
        u, _ = bare(SafetyInputs(inputs.x, u_ref=u_ref), phi_bare)
        u0, _ = bare(SafetyInputs(inputs.x), phi_bare)
    assert torch.allclose(u, u_ref, atol=1e-9) and torch.allclose(u0, torch.zeros_like(u0), atol=1e-9)
    inputs.u_ref = u_ref
    torch_path = SafetyLayer(layer.dynamics, layer.barriers, layer.clfs, method="enumerate", warm_start=False)
    with torch.no_grad():
        u_torch, _ = torch_path(inputs, phi)
        u_rollout, _ = layer(inputs, phi)
        inputs.u_ref = None
        u_centred, _ = layer(inputs, phi)
    assert (u_torch - u_rollout).abs().max() < 1e-7
    assert (u_rollout - u_centred).abs().max() > 1e-3  # u_ref moved the solution


def _frenet_pairs(seed, A=7, K=5, ny=6):
    g = torch.Generator().manual_seed(seed)
    u = lambda *s: torch.rand(*s, generator=g, dtype=D64)  # noqa: E731
    x = torch.stack([20 * u(A), 2 * u(A) - 1, 0.6 * u(A) - 0.3, 12 * u(A), 0.04 * (u(A) - 0.5)], -1)
    y = torch.stack([x[:, None, 0] + 16 * u(A, K) - 8, 6 * u(A, K) - 3, 12 * u(A, K), 0.4 * u(A, K) - 0.2,
                     4 + u(A, K), 1.8 + 0.2 * u(A, K)], -1)[..., :ny]
    gains = 0.5 + 3 * u(A, K, 2)
    mask = u(A, K) < 0.7
    return x, y, gains, mask


@pytest.mark.parametrize("power,across_share", [(2, 0.5), (4, 0.5), (8, 0.8)])
def test_compiled_ellipse_rows_match_the_torch_closed_form(power, across_share):
    """The rollout kernels give the torch closed form's rows (masked slots: G = 0, h = b = +inf),
    for the symmetric corner fit and the booths' one."""
    from hmarl_cbf.safety import frenet_ellipse_distance

    dyn = FrenetBicycle(wheelbase=2.47)
    bar = frenet_ellipse_distance("vehicles", 0.8, 0.3, power=power, across_share=across_share)
    x, y, gains, mask = _frenet_pairs(power)
    G0, h0, b0 = bar.analytic(x[:, None].expand(-1, y.shape[1], -1), y, x.new_zeros(*y.shape[:2], 0), dyn, gains)
    G1, h1, b1 = bar.compiled(dyn)(x.numpy(), y.numpy(), None, gains.numpy(), mask.numpy())
    m = mask.numpy()
    assert abs(G1[m] - G0.numpy()[m]).max() < 1e-10 * (1 + abs(G0).max().item())
    assert abs(h1[m] - h0.numpy()[m]).max() < 1e-10 * (1 + abs(h0).max().item())
    assert abs(b1[m] - b0.numpy()[m]).max() < 1e-12 * (1 + abs(b0).max().item())
    assert (G1[~m] == 0).all() and (h1[~m] == math.inf).all() and (b1[~m] == math.inf).all()
    assert bar.compiled(DoubleIntegrator()) is None  # no kernel for other models: torch rows


@pytest.mark.parametrize("fixed", [False, True])
def test_compiled_road_rows_match_the_torch_closed_form(fixed):
    dyn = FrenetBicycle(wheelbase=2.47)
    bar = corridor("road", index=1, lower=-2.0 if fixed else None, upper=2.5 if fixed else None)
    x, _, gains, _ = _frenet_pairs(5, K=2)
    edges = torch.stack([-3 + x[:, 0] * 0.01, 3.5 - x[:, 0] * 0.02], -1)
    mask = torch.tensor([[True, True], [False, True], [True, False]] * 3)[:x.shape[0]]
    G0, h0, b0 = bar.analytic(x, edges, x.new_zeros(x.shape[0], 0), dyn, gains)
    G1, h1, b1 = bar.compiled(dyn)(x.numpy(), edges.numpy(), None, gains.numpy(), mask.numpy())
    m = mask.numpy()
    assert abs(G1[m] - G0.numpy()[m]).max() < 1e-12 and abs(h1[m] - h0.numpy()[m]).max() < 1e-10
    assert abs(b1[m] - b0.numpy()[m]).max() < 1e-12 and (h1[~m] == math.inf).all()
    assert corridor("road", index=0).compiled(dyn) is None  # only the lateral coordinate has a kernel


def test_compiled_clf_rows_and_dynamics_match_torch():
    from hmarl_cbf.safety import compiled, lateral_heading_tracking
    from hmarl_cbf.safety.lie import clf_rows

    dyn = FrenetBicycle(wheelbase=2.47)
    x, _, _, _ = _frenet_pairs(2)
    f, g = dyn.compiled_f_g()(x.numpy())
    assert abs(f - dyn.f(x).numpy()).max() < 1e-12 and abs(g - dyn.g(x).numpy()).max() < 1e-12
    rate = torch.linspace(0.5, 3.0, x.shape[0], dtype=D64)
    lateral = torch.linspace(-4, 4, x.shape[0], dtype=D64)[:, None]
    for clf, target in ((state_tracking("speed", (3,)), 10 + x[:, :1]),
                        (lateral_heading_tracking("heading"), lateral),
                        (lateral_heading_tracking("heading", gain_in_target=True, scale=0.3),
                         torch.cat([lateral, torch.linspace(0.05, 0.3, x.shape[0], dtype=D64)[:, None]], -1)),
                        (lateral_heading_tracking("heading", gain_in_target=True, scale_in_target=True),
                         torch.cat([lateral, torch.linspace(0.05, 0.3, x.shape[0], dtype=D64)[:, None],
                                    torch.linspace(0.2, 1.0, x.shape[0], dtype=D64)[:, None]], -1))):
        lg0, r0, V0 = clf_rows(clf.fn, x, target, dyn, lambda v: rate * v, clf.grad)
        V, dv = clf.compiled_grad(x.numpy(), target.numpy())
        lg1, r1 = compiled.clf_rows(V, dv, f, g, rate.numpy())
        assert abs(V - V0.numpy()).max() < 1e-12
        assert abs(lg1 - lg0.numpy()).max() < 1e-12 and abs(r1 - r0.numpy()).max() < 1e-10
    # a per-agent scale σ prices the same heading error as the constant one does
    both = torch.cat([lateral, torch.full_like(lateral, 0.2)], -1)
    V_const, _ = lateral_heading_tracking("h", gain_in_target=True, scale=0.3).compiled_grad(x.numpy(), both.numpy())
    V_agent, _ = lateral_heading_tracking("h", gain_in_target=True, scale_in_target=True).compiled_grad(
        x.numpy(), torch.cat([both, torch.full_like(lateral, 0.3)], -1).numpy())
    assert abs(V_const - V_agent).max() < 1e-15 and V_const.max() > 0
    with pytest.raises(ValueError, match="scale_in_target needs gain_in_target"):
        lateral_heading_tracking("h", scale_in_target=True)


def test_rollout_path_uses_compiled_rows_only_where_every_part_has_them(monkeypatch):
    """A driving layer's rollout builds its whole QP with the kernels; a family without one
    (the paper's circle) keeps the torch rows: the same controls either way, and certify too."""
    from hmarl_cbf.safety import layer as layer_module

    calls = []
    real = layer_module.CompiledBackend
    monkeypatch.setattr(layer_module, "CompiledBackend", lambda *a: calls.append(1) or real(*a))
    layer, inputs, phi = _driving_layer_and_inputs(seed=4, warm_start=False)
    with torch.no_grad():
        u1, _ = layer(inputs, phi)
        assert len(calls) == 1
        u_nom = torch.randn(*u1.shape, dtype=D64)
        c1, ci1 = layer.certify(inputs, u_nom)
        assert len(calls) == 2
        torch_path = SafetyLayer(layer.dynamics, layer.barriers, layer.clfs, method="enumerate", warm_start=False)
        u0, _ = torch_path(inputs, phi)
        c0, ci0 = torch_path.certify(inputs, u_nom)
        assert len(calls) == 2
        assert (u0 - u1).abs().max() < 1e-7 and (c0 - c1).abs().max() < 1e-7 and torch.equal(ci0.status, ci1.status)
        circle = SafetyLayer(layer.dynamics, layer.barriers + [frenet_agent_distance("circle", 2.0)], layer.clfs)
        inputs.others["circle"], inputs.masks["circle"] = inputs.others["vehicles"][..., :4], inputs.masks["vehicles"]
        circle(inputs, circle.spec.default(D64))
        assert len(calls) == 2
    phi = phi.clone().requires_grad_(True)
    layer(inputs, phi)[0].sum().backward()  # with a gradient: the torch rows
    assert len(calls) == 2 and phi.grad is not None


def test_rollout_path_with_compiled_rows_handles_broken_states_and_bad_configuration():
    layer, inputs, phi = _driving_layer_and_inputs(seed=6)
    inputs.x[0, 1, :] = torch.nan
    with torch.no_grad():
        u, info = layer(inputs, phi)
    assert torch.isfinite(u).all() and info.fallback[0, 1] and info.fallback.sum() == 1
    bad = SafetyLayer(layer.dynamics, layer.barriers[:2] + [corridor("road", index=1, as_bounds=True)], layer.clfs)
    with torch.no_grad(), pytest.raises(ValueError, match="as_bounds=True produced a row that involves several"):
        bad(inputs, bad.spec.default(D64))


def _planar_states(dyn, A, g):
    u = lambda *s: torch.rand(*s, generator=g, dtype=D64)  # noqa: E731
    if isinstance(dyn, DoubleIntegrator):
        return torch.stack([4 * u(A), 4 * u(A), 2 * u(A) - 1, 2 * u(A) - 1], -1)
    th = 2 * math.pi * u(A)
    return torch.stack([4 * u(A), 4 * u(A), th.cos(), th.sin(), 2 * u(A) - 0.5], -1)


@pytest.mark.parametrize("model", ["double_integrator", "double_integrator_dt", "bicycle"])
def test_compiled_lidar_rows_match_the_torch_closed_forms(model):
    """Every LiDAR barrier family's kernel gives its torch closed form's rows, under both agent
    models; the dynamics kernels give f and g; the bicycle's velocity CLF kernel gives the
    autodiff CLF row."""
    from hmarl_cbf.safety import bicycle_agent_distance, compiled, halfspace, velocity_vector_tracking_bicycle
    from hmarl_cbf.safety.lie import clf_rows

    dyn = {"double_integrator": DoubleIntegrator(), "double_integrator_dt": DoubleIntegrator(dt=0.03),
           "bicycle": UnicycleBicycle()}[model]
    g = torch.Generator().manual_seed(7)
    A, K = 9, 4
    x = _planar_states(dyn, A, g)
    gains = 0.5 + 3 * torch.rand(A, K, 2, generator=g, dtype=D64)
    mask = torch.rand(A, K, generator=g) < 0.7
    normal = torch.nn.functional.normalize(torch.randn(A, K, 2, generator=g, dtype=D64), dim=-1)
    families = [(halfspace("walls", 0.05), torch.cat([normal, torch.rand(A, K, 1, generator=g, dtype=D64)], -1)),
                (corridor("x", 0, 0.0, 4.0), None), (corridor("y", 1, 0.0, 4.0), None)]
    if model == "bicycle":
        families.append((bicycle_agent_distance("agents", 0.1), _planar_states(dyn, A * K, g).reshape(A, K, 5)))
    else:
        discs = torch.cat([4 * torch.rand(A, K, 2, generator=g, dtype=D64),
                           0.3 * torch.rand(A, K, 1, generator=g, dtype=D64)], -1)
        families += [(agent_distance("agents", 0.1), _planar_states(dyn, A * K, g).reshape(A, K, 4)),
                     (circle_obstacle("discs", 0.05), discs)]
    for bar, y in families:
        shape = torch.full((A, bar.n_shape_params), 0.5, dtype=D64)
        if bar.needs_other:
            rows_t = bar.analytic(x[:, None].expand(-1, K, -1), y, shape[:, None].expand(-1, K, -1), dyn, gains)
            m = mask
        else:
            rows_t = bar.analytic(x, None, shape, dyn, gains[:, :2])
            m = mask[:, :2]
        G1, h1, b1 = bar.compiled(dyn)(x.numpy(), None if y is None else y.numpy(), shape.numpy(),
                                       np.ascontiguousarray(gains[:, :m.shape[1]].numpy()), m.numpy())
        mk = m.numpy()
        for got, want in zip((G1, h1, b1), rows_t, strict=True):
            want = want.numpy()
            assert abs(got[mk] - want[mk]).max() < 1e-10 * (1 + abs(want[mk]).max()), bar.name
        assert (h1[~mk] == math.inf).all() and (G1[~mk] == 0).all()
    f, gm = dyn.compiled_f_g()(x.numpy())
    assert abs(f - dyn.f(x).numpy()).max() < 1e-12 and abs(gm - dyn.g(x).numpy()).max() < 1e-12
    if model == "bicycle":
        clf = velocity_vector_tracking_bicycle("velocity")
        target = torch.randn(A, 2, generator=g, dtype=D64)
        rate = torch.full((A,), 1.5, dtype=D64)
        lg0, r0, _ = clf_rows(clf.fn, x, target, dyn, lambda v: rate * v)  # forward-mode autodiff
        V, dv = clf.compiled_grad(x.numpy(), target.numpy())
        lg1, r1 = compiled.clf_rows(V, dv, f, gm, rate.numpy())
        assert abs(lg1 - lg0.numpy()).max() < 1e-10 and abs(r1 - r0.numpy()).max() < 1e-10


@pytest.mark.parametrize("name", ["lidar-target", "lidar-spread", "lidar-bicycle-target"])
def test_lidar_rollouts_use_compiled_rows_and_match_the_torch_path(name, monkeypatch):
    """Every LiDAR env's layer has kernels for all its parts, so its rollouts build the QP
    in numpy: the same controls, statuses and barrier values as the torch path."""
    from hmarl_cbf.envs import make_env
    from hmarl_cbf.safety import layer as layer_module

    calls = []
    real = layer_module.CompiledBackend
    monkeypatch.setattr(layer_module, "CompiledBackend", lambda *a: calls.append(1) or real(*a))
    env = make_env(name, num_envs=8, seed=1, dtype=D64)
    layer = env.make_safety_layer(warm_start=False)
    torch_path = env.make_safety_layer(method="enumerate", warm_start=False)
    g = torch.Generator().manual_seed(0)
    skills = env.make_skills()
    with torch.no_grad():
        for _ in range(5):
            skill = torch.randint(0, len(skills), (env.num_envs, env.n_agents), generator=g)
            skills.start(env, skill)
            inputs = env.safety_inputs(skills.clf_targets())
            phi = layer.spec.squash(torch.randn(env.num_envs, env.n_agents, layer.spec.dim, generator=g, dtype=D64))
            u1, i1 = layer(inputs, phi)
            u0, i0 = torch_path(inputs, phi)
            assert torch.equal(i0.status, i1.status) and torch.equal(i0.relaxed, i1.relaxed)
            assert (u0 - u1).abs().max() < 1e-7
            assert all((i0.barrier_values[k] - i1.barrier_values[k]).abs().nan_to_num().max() < 1e-9
                       for k in i0.barrier_values)
            env.step(u1)
    assert len(calls) == 5


def test_rollout_path_broadcasts_parameters_like_the_torch_path():
    """φ given per env ([B, 1, dim]), per agent slot ([1, N, dim]) or once ([dim]) gives the same
    controls on the compiled rows as the torch path; a wrong size is a clear error."""
    layer, inputs, phi = _driving_layer_and_inputs(seed=8, B=2, N=3, warm_start=False)
    torch_path = SafetyLayer(layer.dynamics, layer.barriers, layer.clfs, method="enumerate", warm_start=False)
    with torch.no_grad():
        for p in (phi[:, :1], phi[:1], phi[0, 0]):
            u1, _ = layer(inputs, p)
            u0, _ = torch_path(inputs, p)
            assert (u0 - u1).abs().max() < 1e-7
        with pytest.raises(ValueError, match=f"size {layer.spec.dim - 1}, expected {layer.spec.dim}"):
            layer(inputs, phi[..., 1:])
