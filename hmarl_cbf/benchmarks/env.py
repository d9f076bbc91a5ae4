"""``hmarl bench env``: env steps/s and agent-steps/s of a batched env, raw and with safety.

*raw*: ``env.step`` with random controls. *safety*: the full evaluation step — skill
bookkeeping with uniformly random skills, safety features, the CBF-QP safety layer at its
default parameters, and ``env.step``. Measured after warm-up, under ``torch.no_grad``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch

from ..envs import make_env
from ..machine import machine_info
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
              "machine": {**machine_info(), "device": device}}
    if json_path:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        Path(json_path).write_text(json.dumps(result, indent=2))
        print(f"wrote {json_path}")
    return result


def bench_metadrive(env_name: str, processes: int, mode: str, n_steps: int = 100, warmup: int = 10, seed: int = 0,
                    env_args: dict | None = None, repeats: int = 3) -> dict:
    """One record of a MetaDrive env with ``processes`` worker processes (one env each).

    *raw*: MetaDrive's own ``step`` with a constant action for every vehicle, in the workers,
    nothing else. *safety*: our whole step (adapter, features, skills, the CBF-QP layer). Both
    run ``repeats`` consecutive blocks of ``n_steps`` and report their whole time (not the
    fastest block: MetaDrive's cost per step follows how many vehicles are alive, so a "fastest
    block" would pick the emptiest traffic). The safety record also splits its time:
    ``metadrive_share`` is the fraction spent inside MetaDrive's ``step`` on the same steps, so
    ``overhead = 1 / metadrive_share − 1`` is the extra time per env step measured side by side,
    independent of traffic differences; ``overhead_per_block`` shows its spread. Every record
    names its ``observation`` mode (``features``: MetaDrive's lidar off; ``lidar``)."""
    env_args = dict(env_args or {})
    if mode == "raw":
        env = make_env(env_name, num_envs=processes, seed=seed, **env_args)
        pool, N = env.pool, env.n_agents
        action = [(np.tile([0.0, 0.3], (N, 1)),)] * processes
        dt = _time_steps(lambda: pool.call("raw_step", action), n_steps * repeats, warmup, 1)
        observation = env.cfg.observation
        env.close()
        return {"env": env_name, "processes": processes, "n_agents": N, "mode": mode, "observation": observation,
                "backend": env.cfg.backend, "env_steps_per_s": processes / dt, "agent_steps_per_s": processes * N / dt}
    if mode != "safety":
        raise ValueError(f"mode must be 'raw' or 'safety', got {mode!r}")
    env = make_env(env_name, num_envs=processes, seed=seed, **env_args)
    gen = torch.Generator().manual_seed(seed)
    skills, layer = env.make_skills(), env.make_safety_layer()
    policy = UniformSkillPolicy(layer.spec.default(env.dtype), gen)
    state = {"obs": env.observation(), "ended": torch.ones(processes, env.n_agents, dtype=torch.bool),
             "metadrive_s": 0.0, "layer_s": 0.0}

    def step():
        skills.start(env, policy.select_skills(state["obs"], skills.availability(env)), state["ended"])
        start = time.perf_counter()
        u, _ = layer(env.safety_inputs(skills.clf_targets()), policy.qp_parameters(state["obs"], skills))
        state["layer_s"] += time.perf_counter() - start
        res = env.step(u)
        state["metadrive_s"] += max(d["timing"]["metadrive_s"] for d in env._data)
        state["obs"], state["ended"] = res.obs, skills.advance(env) | env.respawned
        if bool(res.done.any()):
            env.reset(env_mask=res.done)
            state["ended"][res.done] = True

    blocks = []
    with torch.no_grad():
        for _ in range(warmup):
            step()
        for _ in range(repeats):
            state["metadrive_s"] = state["layer_s"] = 0.0
            start = time.perf_counter()
            for _ in range(n_steps):
                step()
            blocks.append((time.perf_counter() - start, state["metadrive_s"], state["layer_s"]))
    env.close()
    total, metadrive_s, layer_s = (sum(b[i] for b in blocks) for i in range(3))
    share = metadrive_s / total
    return {"env": env_name, "processes": processes, "n_agents": env.n_agents, "mode": mode,
            "observation": env.cfg.observation, "backend": env.cfg.backend,
            "env_steps_per_s": processes * n_steps * repeats / total,
            "agent_steps_per_s": processes * env.n_agents * n_steps * repeats / total,
            "metadrive_share": share, "overhead": 1.0 / share - 1.0, "layer_ms": 1000 * layer_s / (n_steps * repeats),
            "overhead_per_block": [t / m - 1.0 if m else None for t, m, _ in blocks]}


def run_metadrive_benchmark(env_name: str, processes=(1, 2), modes=("raw", "safety"), n_steps: int = 100,
                            json_path: str | None = None, env_args: dict | None = None, repeats: int = 3) -> dict:
    """Raw MetaDrive vs adapter + safety layer, with 1 and 2 processes, side by side in one run;
    prints the ratios the issue's targets are stated in and optionally writes JSON. With
    ``env_args["backend"] == "ray"`` every record is measured on the local pool too, beside
    the Ray actors' (each record names its ``backend``): Ray's transport overhead
    (``ray_overhead_<mode>_<p>_workers`` = local env steps/s over Ray's − 1) and its 2-worker
    speedup over the local pool's (``ray_speedup_share_<mode>``)."""
    env_args = dict(env_args or {})
    backends = ["local", "ray"] if env_args.get("backend") == "ray" else [env_args.get("backend", "local")]
    records = []
    print(f"{'env':<26} {'backend':>7} {'proc':>4} {'agents':>6} {'mode':>7} {'env steps/s':>12} "
          f"{'agent-steps/s':>14} {'overhead':>9}")
    for mode in modes:
        for p in processes:
            for backend in backends:
                rec = bench_metadrive(env_name, p, mode, n_steps=n_steps, env_args={**env_args, "backend": backend},
                                      repeats=repeats)
                records.append(rec)
                over = f"{rec['overhead']:>8.1%}" if "overhead" in rec else ""
                print(f"{env_name:<26} {backend:>7} {p:>4} {rec['n_agents']:>6} {mode:>7} "
                      f"{rec['env_steps_per_s']:>12.1f} {rec['agent_steps_per_s']:>14.0f} {over:>9}")
    by = {(r["backend"], r["mode"], r["processes"]): r["env_steps_per_s"] for r in records}
    ratios = {}
    first = backends[0]
    for mode in modes:
        if (first, mode, 1) in by and (first, mode, 2) in by:
            ratios[f"{mode}_speedup_2_processes"] = by[(first, mode, 2)] / by[(first, mode, 1)]
    for p in processes:
        if (first, "raw", p) in by and (first, "safety", p) in by:
            ratios[f"raw_over_safety_sps_{p}_processes"] = by[(first, "raw", p)] / by[(first, "safety", p)]
    if "ray" in backends and len(backends) > 1:
        for mode in modes:
            for p in processes:
                ratios[f"ray_overhead_{mode}_{p}_workers"] = by[("local", mode, p)] / by[("ray", mode, p)] - 1.0
            if all(("ray", mode, q) in by for q in (1, 2)) and f"{mode}_speedup_2_processes" in ratios:
                ray_speedup = by[("ray", mode, 2)] / by[("ray", mode, 1)]
                ratios[f"ray_speedup_share_{mode}"] = ray_speedup / ratios[f"{mode}_speedup_2_processes"]
    for key, value in ratios.items():
        print(f"  {key:<40} {value:.2f}")
    from ..envs.metadrive.assets import asset_mode, metadrive_version

    result = {"records": records, "ratios": ratios,
              "timing": f"{repeats} blocks of {n_steps} steps after 10 warm-up steps, all timed; overhead = time "
                        "per step outside MetaDrive's step / time inside it, on the same steps",
              "machine": {**machine_info(), "metadrive": metadrive_version(), "metadrive_assets": asset_mode()}}
    if json_path:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        Path(json_path).write_text(json.dumps(result, indent=2))
        print(f"wrote {json_path}")
    return result
