"""Smoke test of the QP benchmark harness (hmarl solver only, tiny settings)."""

import json

from hmarl_cbf.benchmarks.qp import make_cbf_workload, run_qp_benchmark

REQUIRED = {"batch", "n", "m", "dtype", "solver", "mode", "median_ms", "max_err"}


def test_workload_shapes_and_infeasible_mask():
    wl = make_cbf_workload(40, 2, 8, "float32", seed=3)
    assert wl["H"].shape == (40, 2, 2) and wl["G"].shape == (40, 8, 2)
    assert wl["F"].shape == wl["w"].shape == (40, 2) and wl["h"].shape == (40, 8)
    assert str(wl["H"].dtype) == "torch.float32"
    assert int(wl["infeasible"].sum()) == 2


def test_quick_benchmark_hmarl_only(tmp_path):
    path = tmp_path / "qp.json"
    run_qp_benchmark(str(path), batches=[16], ns=[2], ms=[8], dtypes=["float64"],
                     solvers=["hmarl"], repeats=1)
    data = json.loads(path.read_text())
    assert {"machine", "records", "ratios"} <= set(data)
    assert data["machine"]["torch"]
    recs = data["records"]
    assert {r["mode"] for r in recs} == {"fwd", "fwd_bwd"}
    for r in recs:
        assert REQUIRED <= set(r), r
        assert (r["batch"], r["n"], r["m"], r["dtype"], r["solver"]) == (16, 2, 8, "float64",
                                                                          "hmarl")
        assert r["median_ms"] is not None and r["median_ms"] > 0
        assert r["max_err"] is not None and r["max_err"] < 1e-8
        assert r["n_infeasible"] == 1
        assert r["nan_count"] == 0
    assert data["grad_checks"][0]["grad_err"] < 1e-5


def test_raising_solver_is_recorded_and_timed_feasible_only(monkeypatch, tmp_path):
    from hmarl_cbf.benchmarks import qp as bench

    real = bench.ADAPTERS["hmarl"]

    def picky(H, F, G, h, lb, ub):
        if H.shape[0] == 16:  # the full batch (with its infeasible instance)
            raise RuntimeError("infeasible instance in batch")
        return real(H, F, G, h, lb, ub)

    monkeypatch.setitem(bench.ADAPTERS, "hmarl", picky)
    out = run_qp_benchmark(None, batches=[16], ns=[2], ms=[8], dtypes=["float64"],
                           solvers=["hmarl"], repeats=1)
    for r in out["records"]:
        assert r["raised"] and r["feasible_only"] and "infeasible instance" in r["error"]
        assert r["median_ms"] is not None and r["max_err"] < 1e-8
        assert r["n_infeasible"] == 1
