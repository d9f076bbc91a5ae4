"""``hmarl report --layout table1``: the paper's Table 1 layout from run directories and
rollout JSONs written by hand (every expected cell worked out in the test's docstring)."""

from __future__ import annotations

import json

from hmarl_cbf.cli import main
from hmarl_cbf.report.tables import run_variant


def _run(path, env, algo, seed, grouping, metrics, **cfg):
    path.mkdir(parents=True)
    (path / "eval.json").write_text(json.dumps({**metrics, "config": {"env": env}, "run": {
        "config": {"env": env, "algo": algo, "seed": seed, "grouping": {"enabled": grouping}, **cfg},
        "env_steps": 300}}))
    (path / "progress.csv").write_text("env_steps,eval/success_rate\n100,0.5\n200,0.8\n")
    return str(path)


def _rollout(path, env, policy, metrics):
    path.write_text(json.dumps({**metrics, "config": {"env": env, "policy": policy, "episodes": 3}}))
    return str(path)


def _cells(text):
    lines = text.strip().splitlines()
    head = [c.strip() for c in lines[0].strip("|").split("|")]
    rows = [[c.strip() for c in ln.strip("|").split("|")] for ln in lines[2:]]
    return head, rows


def test_variants_group_apart_and_each_cell_is_its_groups_mean_and_std(tmp_path, capsys):
    """Merging: on-policy seeds with success 0.9 and 1.0 -> "0.950 ± 0.050", time 200 and 300
    -> "250.000 ± 50.000"; on-policy + grouping (one seed, success 0.7) is its own column, not
    merged into the first; a `low_level_gradient=through_qp` run is a fifth column. Rules
    (merging 0.8) and uniform skills (merging 0.6) from rollout JSONs. The intersection has
    only a rules rollout: its run cells are "—"; the paper's on-policy success column reads
    0.99 / 0.97. Seven metric rows per scenario, five scenarios."""
    base = {"crash_rate": 0.0, "out_of_road_rate": 0.0, "success_weighted_energy": 10.0, "safety_rate_exact": 1.0,
            "qp_infeasible_rate": 0.01}
    runs = [_run(tmp_path / "a", "metadrive-merging", "hmarl-cbf", 0, False,
                 {**base, "success_rate": 0.9, "success_weighted_time": 200.0}),
            _run(tmp_path / "b", "metadrive-merging", "hmarl-cbf", 1, False,
                 {**base, "success_rate": 1.0, "success_weighted_time": 300.0}),
            _run(tmp_path / "c", "metadrive-merging", "hmarl-cbf", 0, True,
                 {**base, "success_rate": 0.7, "success_weighted_time": 400.0}),
            _run(tmp_path / "d", "metadrive-merging", "hmarl-cbf", 0, False,
                 {**base, "success_rate": 0.5, "success_weighted_time": 500.0}, low_level_gradient="through_qp")]
    rollouts = [_rollout(tmp_path / "r1.json", "metadrive-merging", "rules", {**base, "success_rate": 0.8}),
                _rollout(tmp_path / "r2.json", "metadrive-merging", "uniform", {**base, "success_rate": 0.6}),
                _rollout(tmp_path / "r3.json", "metadrive-intersection", "rules", {**base, "success_rate": 0.62})]
    out = tmp_path / "rep"
    assert main(["report", "--layout", "table1", *runs, *rollouts, "--out", str(out)]) == 0
    head, rows = _cells((out / "table1.md").read_text())
    assert head == ["env", "agents", "metric", "HMARL-CBF on-policy", "on-policy + grouping", "off-policy",
                    "off-policy + grouping", "hmarl-cbf + low_level_gradient=through_qp", "rules", "uniform skills",
                    "paper (on-policy)"]
    assert len(rows) == 5 * 7
    col = {h: k for k, h in enumerate(head)}
    merging = {r[2]: r for r in rows[:7]}
    assert rows[0][:2] == ["merging", "15"] and rows[7][:2] == ["intersection", "30"]
    assert merging["success ↑"][col["HMARL-CBF on-policy"]] == "0.950 ± 0.050"
    assert merging["time ↓"][col["HMARL-CBF on-policy"]] == "250.000 ± 50.000"
    assert merging["success ↑"][col["on-policy + grouping"]] == "0.700 ± 0.000"
    assert merging["success ↑"][col["hmarl-cbf + low_level_gradient=through_qp"]] == "0.500 ± 0.000"
    assert merging["success ↑"][col["off-policy"]] == "—"
    assert merging["success ↑"][col["rules"]] == "0.800" and merging["success ↑"][col["uniform skills"]] == "0.600"
    assert merging["success ↑"][col["paper (on-policy)"]] == "0.99"
    assert merging["crash ↓"][col["paper (on-policy)"]] == "—"
    intersection = {r[2]: r for r in rows[7:14]}
    assert intersection["success ↑"][col["HMARL-CBF on-policy"]] == "—"
    assert intersection["success ↑"][col["rules"]] == "0.620"
    assert intersection["success ↑"][col["uniform skills"]] == "—"
    assert intersection["success ↑"][col["paper (on-policy)"]] == "0.97"
    assert (out / "table1.tex").read_text().count(r"\\") == 1 + 5 * 7
    assert (out / "table1_curves.png").stat().st_size > 0


def test_a_variant_names_what_distinguishes_a_run():
    assert run_variant({"algo": "hmarl-cbf"}) == ""
    assert run_variant({"grouping": {"enabled": True}}) == "grouping"
    assert run_variant({"grouping": {"enabled": True}, "low_level_gradient": "through_qp"}) == \
        "grouping + low_level_gradient=through_qp"
    assert run_variant({"low_level_gradient": "score"}) == ""
    assert run_variant({"grouping": {"enabled": True, "group_size": 1}}) == "grouping(group_size=1)"
    assert run_variant({"grouping": {"enabled": False, "group_size": 1}}) == ""
    assert run_variant({"low_level": "fixed"}) == "low_level=fixed"
    assert run_variant({"init_low_level": "runs/a", "freeze_low_level": True}) == \
        "init_low_level=runs/a + freeze_low_level=True"


def test_table1_refuses_a_lidar_run_and_a_json_that_is_no_rollout(tmp_path, capsys):
    lidar = _run(tmp_path / "l", "lidar-target", "hmarl-cbf", 0, False, {"success_rate": 0.9})
    assert main(["report", "--layout", "table1", lidar, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "MetaDrive scenarios" in err[0] and "lidar-target" in err[0]
    assert main(["report", "--layout", "table1", "--rollouts", lidar, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--layout table1 takes" in err[0]
    bad = tmp_path / "x.json"
    bad.write_text(json.dumps({"success_rate": 1.0}))
    assert main(["report", "--layout", "table1", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a rollout JSON" in err[0]


def test_the_runs_layout_keeps_grouping_apart(tmp_path):
    """The default layout groups by (env, algo, variant) too: the grouping run is its own row."""
    m = {"reward": -1.0, "safety_rate_exact": 1.0}
    runs = [_run(tmp_path / "a", "metadrive-merging", "hmarl-cbf", 0, False, {**m, "success_rate": 0.9}),
            _run(tmp_path / "b", "metadrive-merging", "hmarl-cbf", 0, True, {**m, "success_rate": 0.7})]
    assert main(["report", "--layout", "runs", *runs, "--out", str(tmp_path / "rep")]) == 0
    _, rows = _cells((tmp_path / "rep" / "table.md").read_text())
    assert sorted(r[1] for r in rows) == ["hmarl-cbf", "hmarl-cbf + grouping"]
