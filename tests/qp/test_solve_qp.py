"""Accuracy, gradients, infeasibility and input checking of ``hmarl_cbf.qp.solve_qp``."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hmarl_cbf.qp import QPInputError, QPStatus, solve_qp
from hmarl_cbf.qp.reference import solve_reference

#: every method; "auto" is the compiled active set on the CPU, which is also asked for by name
METHODS = ["enumerate", "interior_point", "auto", "active_set"]


def random_qps(B, n, m, seed, dtype=torch.float64, degenerate=False):
    """Random strictly convex QPs with box bounds; ``degenerate`` adds hard cases."""
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(B, n, n, generator=g, dtype=dtype)
    H = A @ A.transpose(1, 2) + 0.1 * torch.eye(n, dtype=dtype)
    F = 2.0 * torch.randn(B, n, generator=g, dtype=dtype)
    G = torch.randn(B, m, n, generator=g, dtype=dtype)
    h = 0.5 * torch.randn(B, m, generator=g, dtype=dtype) + 0.6
    if degenerate:
        third = B // 3
        G[:third, 1] = G[:third, 0]  # duplicate constraints
        h[:third, 1] = h[:third, 0]
        G[third : 2 * third, 1] = G[third : 2 * third, 0] + 1e-7 * torch.randn(
            third, n, generator=g, dtype=dtype
        )  # nearly parallel rows
        F[2 * third :] = 50.0 * F[2 * third :]  # optimum pushed onto the bounds
    return H, F, G, h


def assert_matches_reference(H, F, G, h, lb, ub, sol, rtol=1e-6):
    n_checked = 0
    for i in range(H.shape[0]):
        status, x_ref = solve_reference(H[i], F[i], G[i], h[i], lb, ub)
        if status == "infeasible":
            assert sol.status[i] == QPStatus.INFEASIBLE, f"problem {i}: missed infeasibility"
            continue
        assert status == "optimal"
        assert sol.status[i] == QPStatus.OPTIMAL, f"problem {i}: status {int(sol.status[i])}"
        err = np.abs(sol.x[i].detach().numpy() - x_ref).max()
        assert err <= rtol * (1.0 + np.abs(x_ref).max()), f"problem {i}: error {err:.2e}"
        n_checked += 1
    return n_checked


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("n,m", [(2, 8), (3, 6), (4, 8)])
def test_matches_reference_solver(method, n, m):
    H, F, G, h = random_qps(400, n, m, seed=n * 100 + m)
    sol = solve_qp(H, F, G, h, lb=-1.0, ub=1.0, method=method)
    assert assert_matches_reference(H, F, G, h, -1.0, 1.0, sol) > 100


@pytest.mark.parametrize("method", METHODS)
def test_degenerate_instances(method):
    H, F, G, h = random_qps(600, 2, 8, seed=7, degenerate=True)
    sol = solve_qp(H, F, G, h, lb=-1.0, ub=1.0, method=method)
    assert assert_matches_reference(H, F, G, h, -1.0, 1.0, sol) > 200
    assert torch.isfinite(sol.x).all()


def test_methods_agree_to_machine_precision():
    H, F, G, h = random_qps(2000, 2, 12, seed=3)
    a = solve_qp(H, F, G, h, lb=-1.0, ub=1.0, method="enumerate")
    b = solve_qp(H, F, G, h, lb=-1.0, ub=1.0, method="interior_point")
    both = (a.status == 0) & (b.status == 0)
    assert both.sum() > 1000
    assert (a.status == b.status).all()
    assert (a.x[both] - b.x[both]).abs().max() < 1e-10
    assert (a.active[both] == b.active[both]).float().mean() > 0.999


def test_kkt_conditions_hold():
    H, F, G, h = random_qps(500, 2, 8, seed=11)
    sol = solve_qp(H, F, G, h, lb=-1.0, ub=1.0)
    ok = sol.optimal
    x, lam = sol.x[ok], sol.lam[ok]
    stat = (H[ok] @ x.unsqueeze(-1)).squeeze(-1) + F[ok]
    stat = stat + (G[ok].transpose(1, 2) @ lam.unsqueeze(-1)).squeeze(-1)
    stat = stat + sol.lam_ub[ok] - sol.lam_lb[ok]
    assert stat.abs().max() < 1e-9
    slack = h[ok] - (G[ok] @ x.unsqueeze(-1)).squeeze(-1)
    assert slack.min() > -1e-9 and (lam * slack).abs().max() < 1e-9 and lam.min() >= 0


@pytest.mark.parametrize("method,n", [("enumerate", 2), ("enumerate", 3), ("interior_point", 3), ("active_set", 2),
                                      ("active_set", 4)])
def test_gradcheck_all_inputs(method, n):
    H, F, G, h = random_qps(4, n, 4, seed=5)
    lb = -torch.ones(4, n, dtype=torch.float64)
    ub = torch.ones(4, n, dtype=torch.float64)
    sol = solve_qp(H, F, G, h, lb=lb, ub=ub, method=method)
    keep = sol.optimal
    args = [t[keep].clone().requires_grad_(True) for t in (H, F, G, h, lb, ub)]

    def fn(H, F, G, h, lb, ub):
        return solve_qp(H, F, G, h, lb=lb, ub=ub, method=method).x

    assert torch.autograd.gradcheck(fn, args, eps=1e-6, atol=1e-5, rtol=1e-4)


def test_shared_parameter_gets_summed_gradient():
    H, F, G, h = random_qps(32, 2, 4, seed=9)
    h_shared = torch.full((4,), 0.3, dtype=torch.float64, requires_grad=True)
    sol = solve_qp(H, F, G, h_shared, lb=-1.0, ub=1.0)
    sol.x.sum().backward()
    h_batch = h_shared.detach().expand(32, 4).clone().requires_grad_(True)
    solve_qp(H, F, G, h_batch, lb=-1.0, ub=1.0).x.sum().backward()
    assert torch.allclose(h_shared.grad, h_batch.grad.sum(0))


def test_float32_inputs_are_solved_exactly_and_returned_as_float32():
    H, F, G, h = random_qps(300, 2, 8, seed=13, dtype=torch.float32)
    sol = solve_qp(H, F, G, h, lb=-1.0, ub=1.0)
    assert sol.x.dtype == torch.float32
    ref = solve_qp(H.double(), F.double(), G.double(), h.double(), lb=-1.0, ub=1.0)
    assert (sol.status == ref.status).all()
    assert (sol.x.double() - ref.x)[ref.optimal].abs().max() < 1e-6


def test_infeasible_problems_are_reported_and_isolated():
    H, F, G, h = random_qps(64, 2, 6, seed=17)
    G[::2, 0] = torch.tensor([1.0, 0.0], dtype=torch.float64)
    G[::2, 1] = torch.tensor([-1.0, 0.0], dtype=torch.float64)
    h[::2, 0], h[::2, 1] = -0.5, -0.5  # x0 <= -0.5 and x0 >= 0.5
    for method in METHODS:
        Hr, Fr, Gr, hr = (t.clone().requires_grad_(True) for t in (H, F, G, h))
        sol = solve_qp(Hr, Fr, Gr, hr, lb=-1.0, ub=1.0, method=method)
        assert (sol.status[::2] == QPStatus.INFEASIBLE).all()
        assert torch.isfinite(sol.x).all() and (sol.x.abs() <= 1.0).all()
        sol.x.sum().backward()
        for t in (Hr, Fr, Gr, hr):
            assert torch.isfinite(t.grad).all()
            assert (t.grad[::2] == 0).all()
        # the feasible half is solved exactly as if alone in its batch
        alone = solve_qp(H[1::2], F[1::2], G[1::2], h[1::2], lb=-1.0, ub=1.0, method=method)
        assert (alone.status == sol.status[1::2]).all()
        assert torch.equal(alone.x, sol.x[1::2].detach()) or (
            (alone.x - sol.x[1::2]).abs().max() < 1e-12
        )


def test_bounds_conflicting_with_rows_are_infeasible():
    H = torch.eye(2, dtype=torch.float64).expand(3, 2, 2)
    F = torch.zeros(3, 2, dtype=torch.float64)
    G = torch.tensor([[[1.0, 0.0]]], dtype=torch.float64).expand(3, 1, 2)
    h = torch.tensor([[-2.0], [-0.5], [0.5]], dtype=torch.float64)
    sol = solve_qp(H, F, G, h, lb=-1.0, ub=1.0)
    assert sol.status.tolist() == [QPStatus.INFEASIBLE, QPStatus.OPTIMAL, QPStatus.OPTIMAL]
    assert torch.allclose(sol.x[1], torch.tensor([-0.5, 0.0], dtype=torch.float64))
    assert torch.allclose(sol.lam[1], torch.tensor([0.5], dtype=torch.float64))


def test_inf_rows_and_unbounded_variables():
    H = torch.eye(2, dtype=torch.float64)
    F = torch.tensor([-5.0, -5.0], dtype=torch.float64)
    G = torch.tensor([[1.0, 0.0], [0.0, 1.0]], dtype=torch.float64)
    h = torch.tensor([torch.inf, 2.0], dtype=torch.float64)
    sol = solve_qp(H, F, G, h, lb=torch.tensor([-torch.inf, -1.0], dtype=torch.float64))
    assert sol.status == QPStatus.OPTIMAL
    assert torch.allclose(sol.x, torch.tensor([5.0, 2.0], dtype=torch.float64))


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda a: a.update(H=-a["H"]), "positive definite"),
        (lambda a: a.update(F=a["F"] * torch.nan), "NaN"),
        (lambda a: a.update(G=a["G"][..., :1]), "G must be"),
        (lambda a: a.update(h=a["h"][:, :2]), "expected"),
        (lambda a: a.update(F=a["F"][:3]), "broadcast"),
        (lambda a: a.update(h=a["h"].float()), "dtype"),
        (lambda a: a.update(H=a["H"][:, :, :1]), "H must be"),
    ],
)
def test_bad_inputs_raise_clear_errors(mutate, message):
    H, F, G, h = random_qps(4, 2, 3, seed=1)
    args = dict(H=H, F=F, G=G, h=h)
    mutate(args)
    with pytest.raises(QPInputError, match=message):
        solve_qp(args["H"], args["F"], args["G"], args["h"], lb=-1.0, ub=1.0)


def test_bad_data_inside_rollouts_gives_numerical_status_not_nan():
    H, F, G, h = random_qps(8, 2, 3, seed=2)
    F[0] = torch.nan
    H[1] = -H[1]
    sol = solve_qp(H, F, G, h, lb=-1.0, ub=1.0, validate=False)
    assert sol.status[:2].tolist() == [QPStatus.NUMERICAL, QPStatus.NUMERICAL]
    assert torch.isfinite(sol.x).all()
    good = solve_qp(H[2:], F[2:], G[2:], h[2:], lb=-1.0, ub=1.0)
    assert (good.x - sol.x[2:]).abs().max() < 1e-12


def test_leading_batch_dims_and_device_dtype_preserved():
    H, F, G, h = random_qps(12, 2, 4, seed=4)
    sol = solve_qp(H.view(3, 4, 2, 2), F.view(3, 4, 2), G.view(3, 4, 4, 2), h.view(3, 4, 4))
    assert sol.x.shape == (3, 4, 2) and sol.status.shape == (3, 4) and sol.lam.shape == (3, 4, 4)
    flat = solve_qp(H, F, G, h)
    assert torch.allclose(sol.x.reshape(12, 2), flat.x)


@pytest.mark.parametrize("m", [12, 30])
def test_many_rows_two_variables_match_reference(m):
    H, F, G, h = random_qps(300, 2, m, seed=m)
    sol = solve_qp(H, F, G, h, lb=-1.0, ub=1.0)
    assert assert_matches_reference(H, F, G, h, -1.0, 1.0, sol) > 20


def test_unknown_method_is_rejected():
    H, F, G, h = random_qps(2, 2, 3, seed=0)
    with pytest.raises(ValueError, match="unknown QP method"):
        solve_qp(H, F, G, h, method="simplex")


@pytest.mark.parametrize("method", METHODS)
def test_empty_batch(method):
    H = torch.eye(2, dtype=torch.float64).expand(0, 2, 2)
    F = torch.zeros(0, 2, dtype=torch.float64, requires_grad=True)
    G, h = torch.zeros(0, 3, 2, dtype=torch.float64), torch.zeros(0, 3, dtype=torch.float64)
    sol = solve_qp(H, F, G, h, lb=-1.0, ub=1.0, method=method)
    sol.x.sum().backward()
    assert sol.x.shape == (0, 2) and sol.status.shape == (0,) and F.grad.shape == (0, 2)


def _cbf_like_batch(B, seed):
    """n = 3 (two controls + a slack that only row 0 uses), rows that are padding (h = inf),
    redundant inside the box, or live, in different numbers per problem."""
    g = torch.Generator().manual_seed(seed)
    m = 10
    G = torch.randn(B, m, 3, generator=g, dtype=torch.float64)
    G[:, 1:, 2] = 0.0
    G[:, 0, 2] = -1.0
    h = 0.5 * torch.randn(B, m, generator=g, dtype=torch.float64) + 1.0
    n_live = torch.randint(1, m - 1, (B,), generator=g)  # at most m - 2 live rows
    rows = torch.arange(m).expand(B, m)
    pad = rows >= n_live.unsqueeze(1)
    h = torch.where(pad & (rows % 2 == 0), torch.full_like(h, torch.inf), h)
    h = torch.where(pad & (rows % 2 == 1), 5.0 + G[..., :2].abs().sum(-1), h)  # redundant in [-1, 1]²
    H = torch.diag_embed(0.5 + torch.rand(B, 3, generator=g, dtype=torch.float64))
    F = torch.randn(B, 3, generator=g, dtype=torch.float64)
    lb = torch.tensor([-1.0, -1.0, -torch.inf], dtype=torch.float64)
    ub = torch.tensor([1.0, 1.0, torch.inf], dtype=torch.float64)
    return H, F, G, h, lb, ub


def test_presolve_drops_rows_without_changing_anything(monkeypatch):
    from hmarl_cbf.qp import layer as qp_layer

    sizes = []
    real = qp_layer._QPFunction.apply
    monkeypatch.setattr(qp_layer._QPFunction, "apply", lambda *a: sizes.append(a[2].shape[1]) or real(*a))

    H, F, G, h, lb, ub = _cbf_like_batch(3000, seed=4)
    F.requires_grad_(True)
    G.requires_grad_(True)
    fin = torch.isfinite(h)
    h_param = torch.where(fin, h, torch.zeros_like(h)).requires_grad_(True)
    outs = []
    for presolve in (True, False):
        hh = torch.where(fin, h_param, torch.full_like(h, torch.inf))
        sol = solve_qp(H, F, G, hh, lb, ub, presolve=presolve, method="enumerate")  # (the torch methods' presolve)
        grads = torch.autograd.grad((sol.x * torch.linspace(-1, 1, 3, dtype=torch.float64)).sum(), (F, G, h_param))
        outs.append((sol, grads))
    (a, ga), (b, gb) = outs
    assert sizes[0] < sizes[1] == 10 + 4  # presolve solved fewer rows (no problem has all 10 live)
    assert (a.status == b.status).all() and (a.status == QPStatus.OPTIMAL).float().mean() > 0.5
    ok = a.status == QPStatus.OPTIMAL
    assert (a.x[ok] - b.x[ok]).abs().max() < 1e-10
    assert (a.lam[ok] - b.lam[ok]).abs().max() < 1e-8 and torch.equal(a.active[ok], b.active[ok])
    for x, y in zip(ga, gb, strict=True):
        assert (x - y).abs().max() < 1e-8
    assert a.lam[~torch.isfinite(h)].abs().max() == 0  # padding rows never bind
    # a subset of the problems agrees with the reference solver
    idx = torch.arange(0, H.shape[0], 40)
    sub = solve_qp(H[idx], F[idx].detach(), G[idx].detach(), h[idx], lb, ub)
    assert assert_matches_reference(H[idx], F[idx].detach(), G[idx].detach(), h[idx], lb.numpy(), ub.numpy(),
                                    sub) > 30


def test_structurally_singular_active_sets_are_skipped():
    from hmarl_cbf.qp.enumeration import n_candidates, n_structural_candidates, row_supports

    G = torch.zeros(1, 12, 3)
    G[0, 0] = torch.tensor([1.0, 1.0, -1.0])  # the CLF row with its slack
    G[0, 1:8, :2] = 1.0  # CBF rows on the two controls
    G[0, 8, 0], G[0, 9, 1], G[0, 10, 0], G[0, 11, 1] = 1.0, 1.0, -1.0, -1.0  # bounds
    supports = row_supports(G)
    # k = 2 loses the two pairs of bounds of one variable; k = 3 must contain row 0
    assert n_structural_candidates(supports, 3) == 1 + 12 + (66 - 2) + 55
    assert n_candidates(12, 3) == 299


@pytest.mark.parametrize("presolve", [True, False])
def test_warm_start_is_exact_and_skips_enumeration_when_the_active_set_holds(monkeypatch, presolve):
    from hmarl_cbf.qp import enumeration

    H, F, G, h, lb, ub = _cbf_like_batch(64, seed=3)
    cold = solve_qp(H, F, G, h, lb, ub, method="enumerate", presolve=presolve)
    # the next "env step": slightly moved data, mostly the same active sets
    g = torch.Generator().manual_seed(4)
    F2 = F + 1e-3 * torch.randn(F.shape, generator=g, dtype=F.dtype)
    ref = solve_qp(H, F2, G, h, lb, ub, method="enumerate", presolve=presolve)
    calls = []
    real = enumeration.solve_enumeration

    def counting(H_, F_, G_, h_, tol=1e-9, warm=None):
        calls.append((H_.shape[0], warm is not None))
        return real(H_, F_, G_, h_, tol, warm)

    monkeypatch.setattr("hmarl_cbf.qp.layer.solve_enumeration", counting)
    monkeypatch.setattr(enumeration, "solve_enumeration", counting)
    warm = solve_qp(H, F2, G, h, lb, ub, method="enumerate", presolve=presolve, warm_start=cold)
    assert torch.allclose(warm.x, ref.x, atol=1e-10) and torch.equal(warm.status, ref.status)
    assert torch.equal(warm.active, ref.active)
    # the guesses that held were not enumerated: only the rest went to the fallback
    assert calls[0] == (64, True) and all(b < 64 for b, used in calls[1:])
    # a guess from unrelated problems is only a cost, never a different answer
    other = solve_qp(*_cbf_like_batch(64, seed=9), method="enumerate", presolve=presolve)
    again = solve_qp(H, F2, G, h, lb, ub, method="enumerate", presolve=presolve, warm_start=other)
    assert torch.allclose(again.x, ref.x, atol=1e-10) and torch.equal(again.status, ref.status)
    # a solution of another shape is ignored
    small = solve_qp(H[:8], F[:8], G[:8], h[:8], lb, ub, method="enumerate")
    assert torch.allclose(solve_qp(H, F2, G, h, lb, ub, method="enumerate", warm_start=small).x, ref.x, atol=1e-10)


def test_warm_started_solutions_have_the_same_gradients():
    H, F, G, h, lb, ub = _cbf_like_batch(16, seed=5)
    first = solve_qp(H, F, G, h, lb, ub, method="enumerate")
    grads = []
    for warm in (None, first):
        Fv, hv = F.clone().requires_grad_(True), h.clone().requires_grad_(True)
        sol = solve_qp(H, Fv, G, hv, lb, ub, method="enumerate", warm_start=warm)
        (sol.x ** 2).sum().backward()
        grads.append((Fv.grad, torch.nan_to_num(hv.grad, posinf=0.0)))
    assert torch.allclose(grads[0][0], grads[1][0], atol=1e-9) and torch.allclose(grads[0][1], grads[1][1], atol=1e-9)


@pytest.mark.parametrize("method", METHODS)
def test_active_flags_include_row_zero(method):
    # row 0 binds (a₀ = 1); rows 1, 2 do not: the padded slots of the active set must not hide row 0
    H = torch.eye(2, dtype=torch.float64).expand(4, 2, 2)
    F = torch.tensor([-2.0, 0.0], dtype=torch.float64).expand(4, 2)
    G = torch.tensor([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]], dtype=torch.float64).expand(4, 3, 2)
    h = torch.tensor([1.0, 5.0, 5.0], dtype=torch.float64).expand(4, 3)
    sol = solve_qp(H, F, G, h, -10.0, 10.0, method=method)
    assert torch.allclose(sol.x, torch.tensor([1.0, 0.0], dtype=torch.float64).expand(4, 2))
    assert sol.active.tolist() == [[True, False, False]] * 4
    assert not sol.active_lb.any() and not sol.active_ub.any()


def test_planar_solver_matches_exhaustive_enumeration():
    """The closed-form two-variable path (dual screen in float32, float64 winner, exhaustive
    fallback) gives the optimum of the general exhaustive enumeration, degenerate and
    infeasible problems included, and uses its fallback only for the problems that need it."""
    from hmarl_cbf.qp import planar
    from hmarl_cbf.qp.enumeration import _solve_chunk
    from hmarl_cbf.qp.kkt import solve_equality_qp
    from hmarl_cbf.qp.problem import prepare

    H, F, G, h = random_qps(900, 2, 10, seed=11, degenerate=True)
    G[-60:, 3], h[-60:, 3] = -G[-60:, 2], -h[-60:, 2] - 0.3  # opposing rows: infeasible
    Hb, Fb, Gb, hb, _ = prepare(H, F, G, h, -1.0, 1.0, validate=True)
    idx, status, x, lam, ok = planar.solve_planar(Hb, Fb, Gb, hb)
    idx_ref, status_ref = _solve_chunk(Hb, Fb, Gb, hb, 1e-9)
    x_ref, lam_ref, _ = solve_equality_qp(Hb, Fb, Gb, hb, idx_ref, idx_ref >= 0)
    assert torch.equal(status, status_ref)
    assert (status == QPStatus.INFEASIBLE).sum() >= 60
    solved = status == QPStatus.OPTIMAL
    assert (x - x_ref)[solved].abs().max() < 1e-10
    assert (lam - lam_ref)[solved].abs().max() < 1e-7 * (1 + lam_ref.abs().max())
    assert ok.all() and (lam >= 0).all()
    # the screen alone settles almost every feasible problem: the fallback sees the infeasible ones
    calls = []
    original = planar._fallback
    planar._fallback = lambda *a: calls.append(a[0].shape[0]) or original(*a)
    try:
        planar.solve_planar(Hb[:200], Fb[:200], Gb[:200], hb[:200])
    finally:
        planar._fallback = original
    assert sum(calls) <= int((status[:200] == QPStatus.INFEASIBLE).sum()) + 10


def test_float_masks_match_bool_logic():
    from hmarl_cbf.qp import masks

    a = torch.tensor([-1.0, 0.0, 2.0, 3.0])
    b = torch.tensor([0.0, 0.0, 3.0, 1.0])
    assert masks.gt(a, b).tolist() == [0.0, 0.0, 0.0, 1.0]
    assert masks.ge(a, b).tolist() == [0.0, 1.0, 0.0, 1.0]
    assert masks.gt(a, 0.5).tolist() == [0.0, 0.0, 1.0, 1.0]
    assert masks.ge(a.unsqueeze(0), b.unsqueeze(1)).shape == (4, 4)


@pytest.mark.parametrize("method", METHODS)
def test_problems_without_rows_or_bounds_are_solved_and_differentiated(method):
    """No G and no bounds: the unconstrained minimiser −H⁻¹F with its exact gradient (every
    method once failed on the empty row set in the backward pass); broken data: NUMERICAL."""
    H, F, _, _ = random_qps(5, 3, 1, seed=11)
    Fg = F.clone().requires_grad_(True)
    sol = solve_qp(H, Fg, method=method)
    assert (sol.status == QPStatus.OPTIMAL).all() and sol.lam.shape == (5, 0)
    assert torch.allclose(sol.x, -torch.linalg.solve(H, F), atol=1e-12)
    sol.x.sum().backward()
    assert torch.allclose(Fg.grad, -torch.linalg.inv(H).sum(1), atol=1e-12)
    F[0, 0] = torch.nan
    bad = solve_qp(H, F, method=method, validate=False)
    assert bad.status[0] == QPStatus.NUMERICAL and (bad.status[1:] == QPStatus.OPTIMAL).all()
    assert torch.isfinite(bad.x).all()
