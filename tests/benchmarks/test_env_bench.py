"""``hmarl bench env`` writes the records the issue asks for."""

from __future__ import annotations

import json

from hmarl_cbf.cli import main


def test_bench_env_records(tmp_path):
    out = tmp_path / "env.json"
    rc = main(["bench", "env", "--env", "lidar-bicycle-target", "--batches", "1", "4", "--steps", "2", "--repeats", "1",
               "--env-arg", "n_agents=3", "--json", str(out)])
    assert rc == 0
    records = json.loads(out.read_text())["records"]
    assert [(r["batch"], r["mode"]) for r in records] == [(1, "raw"), (4, "raw"), (1, "safety"), (4, "safety")]
    for r in records:
        assert set(r) == {"env", "batch", "n_agents", "mode", "env_steps_per_s", "agent_steps_per_s"}
        assert r["env"] == "lidar-bicycle-target" and r["n_agents"] == 3
        assert r["env_steps_per_s"] > 0
        assert abs(r["agent_steps_per_s"] - 3 * r["env_steps_per_s"]) < 1e-6 * r["agent_steps_per_s"]
