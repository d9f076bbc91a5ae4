"""The two-variable solver's parts: closed-form backward, Farkas certificates, scratch memory."""

from __future__ import annotations

import torch
from test_solve_qp import random_qps

from hmarl_cbf.qp import QPStatus, planar
from hmarl_cbf.qp.kkt import kkt_backward
from hmarl_cbf.qp.problem import prepare
from hmarl_cbf.qp.scratch import MAX_KEPT_ELEMENTS, scratch


def _prepared(B, m, seed, degenerate=False):
    H, F, G, h = random_qps(B, 2, m, seed=seed, degenerate=degenerate)
    Hb, Fb, Gb, hb, _ = prepare(H, F, G, h, -1.0, 1.0, validate=True)
    return Hb, Fb, Gb, hb


def test_closed_form_backward_matches_the_kkt_solve():
    """Every kind of active set (none, one row, two rows, unsolved) gets the gradients of the
    padded 4 × 4 KKT solve."""
    H, F, G, h = _prepared(600, 6, seed=3, degenerate=True)
    G[-40:, 3], h[-40:, 3] = -G[-40:, 2], -h[-40:, 2] - 0.2  # infeasible: zero gradients
    idx, status, x, lam, _ = planar.solve_planar(H, F, G, h)
    sizes = (idx >= 0).sum(1)
    solved = status == QPStatus.OPTIMAL
    assert all(int(((sizes == k) & solved).sum()) > 20 for k in (0, 1, 2)) and int((~solved).sum()) >= 40
    g = torch.randn(600, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    ours = planar.planar_backward(planar.inverse(H), G, x, lam, idx, g, solved)
    ref = kkt_backward(H, G, x, lam, idx, idx >= 0, g, solved)
    for a, b in zip(ours, ref, strict=True):
        assert (a - b).abs().max() < 1e-9 * (1.0 + b.abs().max())
    assert all(t[~solved].abs().max() == 0 for t in ours)


def test_farkas_certificate_never_fires_on_feasible_problems():
    """Whatever winner it is given, the certificate holds only for infeasible problems (it is
    a Farkas proof), and it proves the infeasible ones from the screen's winner."""
    H, F, G, h = _prepared(800, 8, seed=9)
    g = torch.Generator().manual_seed(1)
    Hinv = planar.inverse(H)
    a0 = -planar.matvec(Hinv, F)
    for _ in range(3):  # arbitrary winners: empty, single rows, pairs
        M = G.shape[1]
        i = torch.randint(-1, M, (800,), generator=g)
        j = torch.randint(0, M, (800,), generator=g)
        idx = torch.stack([i, torch.where((i >= 0) & (j > i), j, -1)], 1)
        x, _, _, rows = planar.kkt_point(H, Hinv, F, G, h, a0, idx)
        excess = planar._row_excess(G, h, x, 1e-9)
        feasible = planar.solve_planar(H, F, G, h)[1] == QPStatus.OPTIMAL
        assert not planar._farkas(G, h, idx, excess, rows, 1e-9)[feasible].any()
    # infeasible ones (two opposing rows, and a row the box cannot meet): certified by the solver itself
    G[:50, 1], h[:50, 1] = -G[:50, 0], -h[:50, 0] - 0.3
    G[50:100, 2], h[50:100, 2] = torch.tensor([1.0, 1.0], dtype=G.dtype), -2.5
    calls = []
    original = planar._fallback
    planar._fallback = lambda *a: calls.append(a[0].shape[0]) or original(*a)
    try:
        status = planar.solve_planar(H, F, G, h)[1]
    finally:
        planar._fallback = original
    assert (status[:100] == QPStatus.INFEASIBLE).all()
    assert sum(calls) <= 10  # the exhaustive check saw (almost) none of them


def test_scratch_memory_is_reused_and_bounded():
    a = scratch(1000, torch.float32, torch.device("cpu"))
    b = scratch(500, torch.float32, torch.device("cpu"))
    assert a.numel() == 1000 and b.numel() == 500 and a.data_ptr() == b.data_ptr()
    assert scratch(500, torch.float64, torch.device("cpu")).data_ptr() != a.data_ptr()  # per dtype
    big = scratch(MAX_KEPT_ELEMENTS + 1, torch.float32, torch.device("cpu"))
    assert big.data_ptr() != scratch(10, torch.float32, torch.device("cpu")).data_ptr()  # not kept
