"""Every barrier family, for every dynamics model it has a closed form for: the torch backend and
the compiled backend of the QP assembly give the same rows and values, and the closed form gives
the rows autodiff derives from the family's ``fn`` (where the family is defined by ``fn`` alone).

A new family joins by one line in ``FAMILIES`` (its samplers of other objects / context)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from hmarl_cbf.safety import DoubleIntegrator, FrenetBicycle, SafetyInputs, SafetyLayer, UnicycleBicycle
from hmarl_cbf.safety.assembly import CompiledBackend, TorchBackend
from hmarl_cbf.safety.barriers import (
    agent_distance,
    bicycle_agent_distance,
    circle_obstacle,
    corridor,
    frenet_ellipse_distance,
    frenet_heading_limit,
    frenet_path_corridor,
    halfspace,
    speed_limit,
)

D64 = torch.float64
B, N, K = 2, 3, 4


def _states(dyn, g):
    """``[B, N, nx]`` ego states away from the models' singular points."""
    u = lambda *s: torch.rand(*s, generator=g, dtype=D64)  # noqa: E731
    if isinstance(dyn, FrenetBicycle):  # [p, d, ψ, v, κ]
        return torch.stack([u(B, N) * 20, u(B, N) * 4 - 2, u(B, N) * 0.6 - 0.3, u(B, N) * 9 + 1,
                            u(B, N) * 0.04 - 0.02], -1)
    if isinstance(dyn, UnicycleBicycle):  # [px, py, cosθ, sinθ, v]
        th = u(B, N) * 6.28
        return torch.stack([u(B, N) * 2, u(B, N) * 2, th.cos(), th.sin(), u(B, N) * 0.8 + 0.1], -1)
    return torch.cat([u(B, N, 2) * 2, u(B, N, 2) - 0.5], -1)  # [px, py, vx, vy]


def _neighbours(x, g):
    """Other agents in the ego's layout, offset from the ego."""
    return x.unsqueeze(2) + 0.4 * torch.randn(B, N, K, x.shape[-1], generator=g, dtype=D64)


def _bicycles(x, g):
    y = _neighbours(x, g)
    th = torch.rand(B, N, K, generator=g, dtype=D64) * 6.28
    y[..., 2], y[..., 3] = th.cos(), th.sin()
    return y


def _discs(x, g):
    return torch.cat([x.unsqueeze(2)[..., :2] + torch.randn(B, N, K, 2, generator=g, dtype=D64),
                      torch.rand(B, N, K, 1, generator=g, dtype=D64) * 0.2], -1)


def _planes(x, g):
    n = torch.randn(B, N, K, 2, generator=g, dtype=D64)
    n = n / n.norm(dim=-1, keepdim=True)
    return torch.cat([n, (n * x.unsqueeze(2)[..., :2]).sum(-1, keepdim=True) - 0.5], -1)


def _vehicles(x, g):
    """``[p_j, d_j, ṗ_j, ḋ_j, a_j, c_j]`` in the ego's Frenet frame."""
    r = lambda *s: torch.rand(*s, generator=g, dtype=D64)  # noqa: E731
    return torch.stack([x[..., 0:1] + r(B, N, K) * 30 - 15, x[..., 1:2] + r(B, N, K) * 8 - 4, r(B, N, K) * 10,
                        r(B, N, K) - 0.5, r(B, N, K) * 3 + 4, r(B, N, K) + 1.8], -1)


def _edges(x, g):
    return torch.stack([x[..., 1] - 1.5 - torch.rand(B, N, generator=g, dtype=D64),
                        x[..., 1] + 1.5 + torch.rand(B, N, generator=g, dtype=D64)], -1)


def _limits(x, g):
    r = torch.rand(B, N, 3, generator=g, dtype=D64)
    return torch.stack([x[..., 3] + 2 * r[..., 0] - 1, -0.3 * r[..., 1], x[..., 0]], -1)


def _offsets(x, g):
    return torch.stack([0.2 * torch.randn(B, N, generator=g, dtype=D64), torch.full((B, N), 0.6, dtype=D64)], -1)


#: ``(family, sampler of its others (pairwise) or context (state family), or None)``.
FAMILIES = [
    (agent_distance("agents", 0.2), _neighbours),
    (circle_obstacle("discs", 0.05), _discs),
    (halfspace("planes", 0.05), _planes),
    (bicycle_agent_distance("bicycles", 0.1), _bicycles),
    (corridor("wall_x", 0, 0.0, 1.5), None),
    (corridor("wall_y", 1, 0.0, 1.5), None),
    (corridor("road", 1), _edges),
    (frenet_ellipse_distance("vehicles", 1.0, 0.3), _vehicles),
    (frenet_ellipse_distance("booths", 1.0, 0.3, power=8, across_share=0.8), _vehicles),
    (frenet_path_corridor("path", recovery=0.1), _edges),
    (speed_limit("speed"), _limits),
    (frenet_heading_limit("heading", 0.3), _offsets),
]
CASES = [(bar, sample, model) for bar, sample in FAMILIES for model in bar.forms]


def _inputs(bar, sample, dyn, seed):
    g = torch.Generator().manual_seed(seed)
    x = _states(dyn, g)
    inputs = SafetyInputs(x)
    if bar.needs_other:
        inputs.others[bar.name] = sample(x, g)
        inputs.masks[bar.name] = torch.rand(B, N, K, generator=g) > 0.25
    elif sample is not None:
        inputs.context[bar.name] = sample(x, g)
    return inputs, g


def _rows(layer, inputs, phi, backend):
    p = layer._flat_phi(phi, inputs.x, backend)
    blocks, values = layer.assembly.barrier_blocks(inputs, p, backend)
    (_, _, G, h), = blocks
    as_t = lambda a: torch.as_tensor(a, dtype=D64)  # noqa: E731
    return as_t(G), as_t(h), {k: as_t(v) for k, v in values.items()}


def _close(a, b, tol):
    """Equal infinities, finite parts within ``tol`` (relative to their size)."""
    assert torch.equal(torch.isinf(a), torch.isinf(b))
    fa, fb = a[torch.isfinite(a)], b[torch.isfinite(b)]
    assert (fa - fb).abs().max() <= tol * (1 + fb.abs().max()), (fa - fb).abs().max()


def test_every_family_has_a_case():
    assert {type(m) for m in (DoubleIntegrator(), UnicycleBicycle(), FrenetBicycle())} <= {
        model for _, _, model in CASES}
    assert len(CASES) >= len(FAMILIES)


@pytest.mark.parametrize("bar, sample, model", CASES, ids=[f"{b.name}-{m.__name__}" for b, _, m in CASES])
def test_both_backends_and_autodiff_give_the_same_rows(bar, sample, model):
    dyn = model()
    layer = SafetyLayer(dyn, [bar])
    for seed in range(3):
        inputs, g = _inputs(bar, sample, dyn, seed)
        phi = layer.spec.squash(torch.randn(B, N, layer.spec.dim, generator=g, dtype=D64))
        A = B * N
        G_t, h_t, v_t = _rows(layer, inputs, phi, TorchBackend(dyn, A, inputs.x))
        plan = layer.assembly.compiled_plan(0)
        assert plan is not None, f"{bar.name} has a form for {model.__name__} but no kernel"
        G_c, h_c, v_c = _rows(layer, inputs, phi, CompiledBackend(plan, A))
        _close(G_c, G_t, 1e-10)
        _close(h_c, h_t, 1e-10)
        _close(v_c[bar.name], v_t[bar.name], 1e-12)
        if bar.requires_form:
            continue
        autodiff = SafetyLayer(dyn, [dataclasses.replace(bar, forms={})])
        G_a, h_a, v_a = _rows(autodiff, inputs, phi, TorchBackend(dyn, A, inputs.x))
        _close(G_t, G_a, 1e-9)
        _close(h_t, h_a, 1e-9)
        _close(v_t[bar.name], v_a[bar.name], 1e-12)
