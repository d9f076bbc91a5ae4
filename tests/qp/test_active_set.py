"""The compiled dual active-set solver (``hmarl_cbf.qp.active_set``): the same optima,
multipliers and statuses as the torch solvers, sound infeasibility on near-dependent rows,
defined output on broken data, and ``solve_qp``'s dispatch to it (forward only)."""

from __future__ import annotations

import pytest
import torch
from test_solve_qp import random_qps

from hmarl_cbf.qp import QPStatus, solve_qp
from hmarl_cbf.qp.active_set import solve_active_set
from hmarl_cbf.qp.layer import uses_active_set
from hmarl_cbf.qp.problem import prepare


def _feasible_qps(B, n, m, seed):
    """Random problems whose rows hold at a point inside the box (many active rows), every
    fifth made infeasible."""
    g = torch.Generator().manual_seed(seed)
    H, F, G, _ = random_qps(B, n, m, seed)
    x0 = 0.4 * torch.rand(B, n, generator=g, dtype=torch.float64) - 0.2
    h = (G @ x0.unsqueeze(-1)).squeeze(-1) + 0.5 * torch.rand(B, m, generator=g, dtype=torch.float64) - 0.05
    h[:, -1] = torch.inf  # an unused row
    G[::5, :2], h[::5, :2] = 0.0, -0.5  # every fifth: a0 <= -0.5 and a0 >= 0.5, infeasible
    G[::5, 0, 0], G[::5, 1, 0] = 1.0, -1.0
    return H, 5.0 * F, G, h


@pytest.mark.parametrize("n,m", [(2, 8), (3, 10), (4, 14), (5, 12)])
def test_same_solution_multipliers_and_status_as_the_torch_solvers(n, m):
    H, F, G, h = _feasible_qps(600, n, m, seed=10 * n + m)
    ref = solve_qp(H, F, G, h, -1.0, 1.0, method="enumerate" if n < 5 else "interior_point")
    sol = solve_qp(H, F, G, h, -1.0, 1.0, method="active_set")
    assert torch.equal(sol.status, ref.status)
    ok = ref.optimal
    assert ok.float().mean() > 0.3 and (~ok).any()
    assert (sol.x[ok] - ref.x[ok]).abs().max() < 1e-9
    assert (sol.lam[ok] - ref.lam[ok]).abs().max() < 1e-6 * (1 + ref.lam[ok].abs().max())
    for a, b in ((sol.lam_lb, ref.lam_lb), (sol.lam_ub, ref.lam_ub)):
        assert (a[ok] - b[ok]).abs().max() < 1e-6 * (1 + b[ok].abs().max())
    # strictly complementary rows are flagged active exactly where the reference has them
    strict = ok.unsqueeze(-1) & ((ref.lam > 1e-7) | ~ref.active)
    assert torch.equal(sol.active[strict], ref.active[strict])
    # unsolved problems: the unconstrained minimiser clipped to the box, no multipliers
    free = torch.linalg.solve(H[~ok], -F[~ok]).clamp(-1.0, 1.0)
    assert torch.allclose(sol.x[~ok], free) and (sol.lam[~ok] == 0).all()


def test_near_dependent_rows_are_infeasible_not_a_wrong_optimum():
    """A MetaDrive step's QP (four variables: controls and two CLF slacks): a CBF row that the
    two control bounds span, unreachable inside them. Rounding in the Schur complement once let
    it be added as independent and the multipliers ran to 1e17 (a violated 'optimum')."""
    H = torch.diag(torch.tensor([1.0, 1.0, 8.0, 8.0], dtype=torch.float64))
    F = torch.zeros(4, dtype=torch.float64)
    G = torch.tensor([[0.0, 0.0693859, -1.0, 0.0], [0.0201911, 0.0, 0.0, -1.0], [-0.0152013, 14.958576, 0.0, 0.0],
                      [-0.0683579, -16.747854, 0.0, 0.0], [-0.1032725, 111.47177, 0.0, 0.0],
                      [0.0017595, 0.4310852, 0.0, 0.0], [-0.0017595, -0.4310852, 0.0, 0.0]], dtype=torch.float64)
    h = torch.tensor([-0.0072216, -0.5158429, 446.612, 1064.1504, 1916.3768, -6.8240976, 21.154377],
                     dtype=torch.float64)
    lb = torch.tensor([-0.6979744, -8.0, -torch.inf, -torch.inf], dtype=torch.float64)
    ub = torch.tensor([0.6979744, 2.909, torch.inf, torch.inf], dtype=torch.float64)
    for method in ("active_set", "enumerate", "interior_point"):
        sol = solve_qp(H, F, G, h, lb, ub, method=method)
        assert sol.status == QPStatus.INFEASIBLE, method
        assert torch.isfinite(sol.x).all() and (sol.x >= lb).all() and (sol.x <= ub).all()


def test_relaxed_cbf_qp_with_large_slack_weight_is_solved():
    """The CBF-relaxed QP of an infeasible MetaDrive step (controls, two CLF slacks, σ with
    weight 1e4): always feasible, and ill-conditioned (near-parallel rows; the optimum's
    reduced system has condition ~1e10). Every method solves it — the enumeration once
    "proved" it infeasible with a tolerance below its own rounding — with or without gradients:
    the same controls and σ, and the same cost to 1e-9 (the cost is ~1e8, so the enumeration's
    candidates can tie on a CLF slack that changes it by 1e-2; the exact methods agree on it)."""
    H = torch.diag(torch.tensor([1.0, 1.0, 8.0, 8.0, 1e4], dtype=torch.float64))
    F = torch.zeros(5, dtype=torch.float64)
    G = torch.tensor([[0.0, -4.4848723, -1.0, 0.0, 0.0], [-0.1979985, 0.0, 0.0, -1.0, 0.0],
                      [-623.85883, 13.640255, 0.0, 0.0, -1.0], [-555.26471, 15.084024, 0.0, 0.0, -1.0],
                      [33.418976, 58.481785, 0.0, 0.0, -1.0], [5.1632876, -0.1093491, 0.0, 0.0, -1.0],
                      [-5.1632876, 0.1093491, 0.0, 0.0, -1.0]], dtype=torch.float64)
    h = torch.tensor([-30.17112, -0.0630068, 1248.5271, -567.4823, 1217.7981, 3.3984585, 16.063120],
                     dtype=torch.float64)
    lb = torch.tensor([-0.5775409, -8.0, -torch.inf, -torch.inf, 0.0], dtype=torch.float64)
    ub = torch.tensor([0.5775409, 2.909, torch.inf, torch.inf, torch.inf], dtype=torch.float64)
    b = solve_qp(H, F, G, h, lb, ub, method="interior_point")
    assert b.status == QPStatus.OPTIMAL
    cost = lambda x: 0.5 * x @ H @ x + F @ x  # noqa: E731
    Fg = F.clone().requires_grad_(True)
    exact = solve_qp(H, F, G, h, lb, ub, method="active_set")
    assert (exact.x - b.x).abs().max() < 1e-6 * (1 + b.x.abs().max())
    for a in (exact, solve_qp(H, F, G, h, lb, ub, method="enumerate"), solve_qp(H, Fg, G, h, lb, ub)):
        x = a.x.detach()
        assert a.status == QPStatus.OPTIMAL
        assert (x[[0, 1, 4]] - b.x[[0, 1, 4]]).abs().max() < 1e-6 * (1 + b.x.abs().max())
        assert abs(cost(x) - cost(exact.x)) < 1e-9 * cost(exact.x)  # (the interior point's: 1e-6)
        assert (G @ x - h).max() < 1e-7 * h.abs().max() and (x >= lb - 1e-9).all() and (x <= ub + 1e-9).all()


def test_broken_data_and_unused_rows():
    H, F, G, h = random_qps(6, 3, 4, seed=5)
    F[0, 1] = torch.nan
    H[1] = -H[1]
    h[2, 0] = -torch.inf
    G[3, 1] = torch.nan  # ... in a row that is switched off: ignored
    h[3, 1] = torch.inf
    Hb, Fb, Gb, hb, _ = prepare(H, F, G, h, -1.0, 1.0, validate=False)
    x, lam, status, idx = solve_active_set(Hb, Fb, Gb, hb)
    assert status[:3].tolist() == [QPStatus.NUMERICAL] * 3
    assert torch.isfinite(x).all() and torch.isfinite(lam).all() and (lam[:3] == 0).all() and (idx[:3] == -1).all()
    G[3, 1], h[3, 1] = 0.0, torch.inf
    ref = solve_qp(H[3:], F[3:], G[3:], h[3:], -1.0, 1.0, method="enumerate")
    assert torch.equal(status[3:], ref.status)
    assert (x[3:][ref.optimal] - ref.x[ref.optimal]).abs().max() < 1e-9


def test_empty_batch_and_no_rows():
    H = torch.eye(2, dtype=torch.float64).expand(0, 2, 2)
    sol = solve_qp(H, torch.zeros(0, 2, dtype=torch.float64), torch.zeros(0, 3, 2, dtype=torch.float64),
                   torch.zeros(0, 3, dtype=torch.float64), method="active_set")
    assert sol.x.shape == (0, 2) and sol.status.shape == (0,)
    H = torch.eye(2, dtype=torch.float64).expand(3, 2, 2)
    sol = solve_qp(H, torch.ones(3, 2, dtype=torch.float64), method="active_set")
    assert torch.allclose(sol.x, -torch.ones(3, 2, dtype=torch.float64)) and (sol.status == 0).all()


def test_auto_runs_it_on_the_cpu_and_differentiates_its_active_set():
    """On the CPU "auto" is the compiled solver, with gradients too: its active set goes to
    the same implicit (KKT) backward, so solutions and gradients equal the torch methods'."""
    H, F, G, h = _feasible_qps(300, 3, 8, seed=9)
    assert uses_active_set("auto", H, F, G, h) and not uses_active_set("enumerate", H, F, G, h)
    grads = []
    for method in ("auto", "enumerate"):
        Hg, Fg, Gg, hg = (t.clone().requires_grad_(True) for t in (H, F, G, h))
        sol = solve_qp(Hg, Fg, Gg, hg, -1.0, 1.0, method=method)
        w = torch.linspace(-1, 1, sol.x.numel(), dtype=sol.x.dtype).view_as(sol.x)
        grads.append((sol, torch.autograd.grad((sol.x * w).sum(), (Hg, Fg, Gg, hg))))
    (a, ga), (b, gb) = grads
    ok = b.optimal
    assert torch.equal(a.status, b.status) and ok.float().mean() > 0.5
    assert (a.x - b.x).detach()[ok].abs().max() < 1e-9
    for x, y in zip(ga, gb, strict=True):
        assert (x - y)[ok].abs().max() < 1e-8 * (1 + y[ok].abs().max())
        assert (x[~ok] == 0).all()  # unsolved problems: zero gradients
    keep = ok.nonzero().squeeze(-1)[:6]  # finite differences where the problem is solved
    torch.autograd.gradcheck(lambda F_: solve_qp(H[keep], F_, G[keep], h[keep], -1.0, 1.0, method="active_set").x,
                             (F[keep].clone().requires_grad_(True),))


def test_float32_in_float32_out():
    H, F, G, h = _feasible_qps(50, 3, 6, seed=2)
    ref = solve_qp(H, F, G, h, -1.0, 1.0, method="enumerate")
    sol = solve_qp(H.float(), F.float(), G.float(), h.float(), -1.0, 1.0, method="active_set")
    assert sol.x.dtype == torch.float32 and sol.lam.dtype == torch.float32
    ok = ref.optimal & sol.optimal
    assert ok.sum() > 10 and (sol.x[ok].double() - ref.x[ok]).abs().max() < 1e-5
