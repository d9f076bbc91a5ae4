"""``hmarl bench env``: env steps/s and agent-steps/s of a batched env, raw and with safety.

*raw*: ``env.step`` with random controls. *safety*: the full evaluation step — skill
bookkeeping with uniformly random skills, safety features, the CBF-QP safety layer at its
default parameters, and ``env.step``. Measured after warm-up, under ``torch.no_grad``.
"""

from __future__ import annotations

import json
import platform
import time
from pathlib import Path

import torch

from ..envs import make_env
from ..rollout import UniformSkillPolicy


def _time_steps(step, n_steps: int, warmup: int, repeats: int) -> float:
    """Seconds per step: the best of ``repeats`` blocks of ``n_steps`` (timeit's convention:
    the fastest block is the least disturbed by other load on the machine)."""
    for _ in range(warmup):
        step()
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(n_steps):
            step()
        best = min(best, (time.perf_counter() - start) / n_steps)
    return best


def bench_env(env_name: str, batch: int, mode: str, n_steps: int = 20, warmup: int = 5, seed: int = 0,
              env_args: dict | None = None, device: str = "cpu", repeats: int = 3) -> dict:
    """One record ``{"env", "batch", "n_agents", "mode", "env_steps_per_s", "agent_steps_per_s"}``."""
    env = make_env(env_name, num_envs=batch, device=device, seed=seed, **(env_args or {}))
    gen = torch.Generator(device=env.device).manual_seed(seed)
    N = env.n_agents
    if mode == "raw":
        def step():
            u = torch.rand(batch, N, env.action_dim, generator=gen, device=env.device) * 2 - 1
            res = env.step(u)
            if bool(res.truncated.any()):
                env.reset(env_mask=res.truncated)
    elif mode == "safety":
        skills, layer = env.make_skills(), env.make_safety_layer()
        policy = UniformSkillPolicy(layer.spec.default(env.dtype).to(env.device), gen)
        state = {"obs": env.observation(), "ended": torch.ones(batch, N, dtype=torch.bool, device=env.device)}

        def step():
            skills.start(env, policy.select_skills(state["obs"], skills.availability(env)), state["ended"])
            u, _ = layer(env.safety_inputs(skills.clf_targets()), policy.qp_parameters(state["obs"], skills))
            res = env.step(u)
            state["obs"], state["ended"] = res.obs, skills.advance(env)
            if bool(res.truncated.any()):
                env.reset(env_mask=res.truncated)
                state["ended"] = state["ended"] | res.truncated.unsqueeze(-1)
    else:
        raise ValueError(f"mode must be 'raw' or 'safety', got {mode!r}")
    with torch.no_grad():
        dt = _time_steps(step, n_steps, warmup, repeats)
    return {"env": env_name, "batch": batch, "n_agents": N, "mode": mode,
            "env_steps_per_s": batch / dt, "agent_steps_per_s": batch * N / dt}


def run_env_benchmark(env_name: str, batches=(1, 64, 1024), modes=("raw", "safety"), n_steps: int = 20,
                      json_path: str | None = None, env_args: dict | None = None, device: str = "cpu",
                      repeats: int = 3) -> dict:
    """Every (batch, mode) record, printed as a table and optionally written as JSON."""
    records = []
    print(f"{'env':<22} {'batch':>6} {'agents':>6} {'mode':>7} {'env steps/s':>12} {'agent-steps/s':>14}")
    for mode in modes:
        for batch in batches:
            rec = bench_env(env_name, batch, mode, n_steps=n_steps, env_args=env_args, device=device,
                            repeats=repeats)
            records.append(rec)
            print(f"{env_name:<22} {batch:>6} {rec['n_agents']:>6} {mode:>7} {rec['env_steps_per_s']:>12.0f} "
                  f"{rec['agent_steps_per_s']:>14.0f}")
    result = {"records": records, "timing": f"best of {repeats} blocks of {n_steps} steps after 5 warm-up steps",
              "machine": {"platform": platform.platform(), "processor": platform.processor(),
                                              "torch": torch.__version__, "threads": torch.get_num_threads(),
                                              "device": device}}
    if json_path:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        Path(json_path).write_text(json.dumps(result, indent=2))
        print(f"wrote {json_path}")
    return result
