"""Every run directory committed under docs/results/ (they back reported numbers) loads with
the current code: its config parses, the agent it describes is built on its env, both its
``best.pt`` and its last ``iter_*.pt`` load into it (networks, optimisers), and the loaded
policy acts (finite skills and QP parameters through the safety layer). A refactor that
breaks a committed run fails here."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from hmarl_cbf.config import load_config
from hmarl_cbf.train import build, latest_checkpoint, load_checkpoint

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"
RUNS = sorted(p.parent for p in RESULTS.rglob("config.yaml") if (p.parent / "checkpoints").is_dir())


def test_the_committed_runs_are_found():
    assert RUNS, f"no run directory under {RESULTS}"


@pytest.mark.parametrize("run", RUNS, ids=[str(r.relative_to(RESULTS)) for r in RUNS])
def test_a_committed_run_loads_and_acts_with_the_current_code(run):
    cfg = load_config(run / "config.yaml")
    cfg.num_envs = 1
    env, skills, layer, agent = build(cfg)
    try:
        for path in (run / "checkpoints" / "best.pt", latest_checkpoint(run)):
            assert path is not None and path.exists(), path
            payload = load_checkpoint(path, agent, cfg)
            for key, value in payload["agent"].items():
                assert torch.equal(agent.state_dict()[key].cpu(), value.cpu()), (path.name, key)
            with torch.no_grad():
                obs = env.observation()
                skill = agent.select_skills(obs, skills.availability(env), deterministic=True)[0]
                assert skill.shape == obs.shape[:2] and skill.min() >= 0 and skill.max() < len(skills)
                skills.start(env, skill)
                phi = agent.sample_qp_parameters(agent.low_obs(obs, skills), deterministic=True)[0]
                u, _ = layer(env.safety_inputs(skills.clf_targets()), phi)
                assert torch.isfinite(phi).all() and torch.isfinite(u).all()
    finally:
        env.close()
