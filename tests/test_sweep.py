"""``hmarl sweep`` on a local Ray (Ray Tune trials): a 2-trial grid of a tiny config writes
ordinary run directories that ``hmarl report`` reads, and ``--resume`` re-runs only the trials
that did not finish."""

from __future__ import annotations

import json

import pytest

from hmarl_cbf.cli import main
from hmarl_cbf.sweep import SWEEP_FILE, SweepSpec, run_sweep

TINY = ["num_envs=2", "env_args.max_steps=8", "env_args.n_agents=3", "total_env_steps=16", "eval_every=0",
        "eval_episodes=2", "checkpoint_every=1", "ppo.epochs=1", "ppo.minibatches=2"]


def test_a_two_trial_sweep_writes_run_directories_that_report_reads(tmp_path):
    out = tmp_path / "sweep"
    assert main(["sweep", "--env", "lidar-target", "--seeds", "0", "1", "--out", str(out), *TINY]) == 0
    runs = [out / "lidar-target_hmarl-cbf" / f"seed_{s}" for s in (0, 1)]
    for run in runs:
        assert json.loads((run / "eval.json").read_text())["success_rate"] >= 0.0
        assert (run / "config.yaml").exists() and any((run / "checkpoints").glob("iter_*.pt"))
    assert json.loads((out / SWEEP_FILE).read_text())["seeds"] == [0, 1]
    assert main(["report", *map(str, runs), "--out", str(tmp_path / "rep")]) == 0
    assert "lidar-target" in (tmp_path / "rep" / "table.md").read_text()
    # resume: the finished trial is kept as it is, the removed one runs again
    kept = (runs[0] / "eval.json").stat().st_mtime_ns
    for f in sorted(runs[1].rglob("*"), reverse=True):
        f.unlink() if f.is_file() else f.rmdir()
    runs[1].rmdir()
    assert main(["sweep", "--resume", str(out)]) == 0
    assert (runs[1] / "eval.json").exists() and (runs[0] / "eval.json").stat().st_mtime_ns == kept


def test_sweep_errors_are_one_line(tmp_path):
    with pytest.raises(FileNotFoundError, match="not a sweep directory"):
        run_sweep(None, tmp_path / "none", resume=True)
    spec = SweepSpec(envs=["lidar-target"], algos=["hmarl-cbf"], seeds=[0], overrides=["ppo.epochz=1"])
    with pytest.raises(ValueError, match="epochz"):  # every trial's config is checked before Ray starts
        run_sweep(spec, tmp_path / "bad")
    assert not (tmp_path / "bad").exists()
    assert main(["sweep", "--env", "lidar-target"]) == 2  # no --out: one line, exit 2
