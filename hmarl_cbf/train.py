"""``hmarl train``: a training run in a run directory, resumable, with periodic evaluation.

A run directory holds ``config.yaml`` (the resolved config), ``progress.csv`` (one row per
iteration; the same scalars go to TensorBoard under ``tb/`` with namespaced tags:
``train/``, ``losses/``, ``eval/``, ``charts/``), ``checkpoints/iter_XXXXXX.pt`` (the last
``keep_checkpoints``), ``checkpoints/best.pt`` (best evaluation reward) and ``eval.json``
(the final evaluation). Checkpoints are written atomically (temporary file + rename) and
hold everything needed to continue exactly: networks, optimisers, iteration, env steps and
every random generator, so ``--resume`` gives the same next update as an uninterrupted run.
"""

from __future__ import annotations

import csv
import json
import pickle
import time
from pathlib import Path

import torch

from .algos import get_algorithm
from .config import ConfigError, TrainConfig, load_config, save_config, to_dict
from .envs import make_env
from .envs.registry import get_env_entry
from .rollout import LearnedSkillPolicy, run_episodes
from .rollout.collector import collect

CHECKPOINT_VERSION = 1


def env_arguments(cfg: TrainConfig) -> dict:
    """The env arguments of a run: ``env_args`` plus the ablation that lives in the env
    (``constraint_dropout``, when set)."""
    return {**cfg.env_args, **({"constraint_dropout": cfg.constraint_dropout} if cfg.constraint_dropout else {})}


def build(cfg: TrainConfig):
    """Env batch, skills, safety layer and agent of a config."""
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    entry = get_algorithm(cfg.algo)
    for key, on in (("freeze_low_level", cfg.freeze_low_level), ("low_level=fixed", cfg.low_level == "fixed")):
        if on and not entry["on_policy"]:
            raise ConfigError(f"config: {key} needs an on-policy algorithm, not {cfg.algo!r}")
    # a MetaDrive worker that dies is replaced and the run goes on (charts/worker_restarts)
    restart = {"restart_workers": True} if get_env_entry(cfg.env).suite == "metadrive" else {}
    env = make_env(cfg.env, num_envs=cfg.num_envs, device=cfg.device, seed=cfg.seed, **restart, **env_arguments(cfg))
    skills, layer = env.make_skills(), env.make_safety_layer()
    algo = entry["cls"]
    target_dim = skills.skills[0].target(env).shape[-1]  # the skills' target vector (low-level input)
    agent = algo(env.obs_dim, env.global_state_dim, len(skills), skills.t_max, layer.spec, target_dim, cfg,
                 n_agents=env.n_agents)
    agent.bind_safety_layer(layer)
    return env, skills, layer, agent.to(cfg.device)


def _atomic_save(obj, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    tmp.replace(path)


def save_checkpoint(run_dir: Path, agent, state: dict, keep: int, best: bool = False) -> Path:
    """Write ``iter_XXXXXX.pt`` (networks, optimisers, counters, generators) and, for agents
    with more training state (replay buffers), ``state_iter_XXXXXX.pt`` next to it — only for
    the newest checkpoint, written first, so the newest always has its state."""
    ck = run_dir / "checkpoints"
    ck.mkdir(parents=True, exist_ok=True)
    payload = {"version": CHECKPOINT_VERSION, "agent": agent.state_dict(),
               **{k: opt.state_dict() for k, opt in agent.optimizers().items()}, **state}
    path = ck / f"iter_{state['iteration']:06d}.pt"
    extra = agent.extra_state()
    if extra:
        _atomic_save(extra, ck / f"state_{path.name}")
    _atomic_save(payload, path)
    for old in sorted(ck.glob("iter_*.pt"))[:-keep]:
        old.unlink()
    for old in ck.glob("state_iter_*.pt"):
        if old.name != f"state_{path.name}":
            old.unlink()
    if best:
        _atomic_save(payload, ck / "best.pt")
    return path


def latest_checkpoint(run_dir: Path) -> Path | None:
    found = sorted((run_dir / "checkpoints").glob("iter_*.pt"))
    return found[-1] if found else None


def _safe_load(path: Path, device) -> dict:
    """A checkpoint file read with torch's safe loader (``weights_only``: tensors, numbers,
    strings and containers of them; no pickled objects, so a run directory from elsewhere
    cannot run code here). Our checkpoints hold nothing else."""
    try:
        return torch.load(path, map_location=device, weights_only=True)
    except pickle.UnpicklingError as err:
        reason = next((line for line in str(err).splitlines() if "Unsupported global" in line), "")
        detail = f" ({reason.strip()})" if reason else ""
        raise ValueError(f"{path}: refused, it holds pickled objects other than plain data (tensors, numbers, "
                         f"strings, lists, dicts), which could run code when loaded{detail}; load only "
                         "checkpoints written by hmarl train") from err


def _regrouped(saved: dict, opt: torch.optim.Optimizer) -> dict:
    """An optimiser state saved with one parameter group (before each network had its own),
    split into ``opt``'s groups: their parameters in order are the single group's."""
    if len(saved["param_groups"]) != 1 or len(opt.param_groups) == 1:
        return saved
    flat, groups, start = saved["param_groups"][0], [], 0
    for group in opt.param_groups:
        groups.append({**flat, "params": flat["params"][start:start + len(group["params"])]})
        start += len(group["params"])
    return {**saved, "param_groups": groups}


#: what a low level is, in an agent's state dict (skill transfer, ``init_low_level``)
LOW_LEVEL_PREFIXES = ("qp_actor.", "low_critic.", "low_value_norm.", "control_log_std")


def transfer_low_level(source: str | Path, agent) -> Path:
    """Load the low level of ``source`` (a run directory's ``best.pt``, or a checkpoint file)
    into ``agent``; the rest of ``agent`` is untouched. Returns the checkpoint read."""
    path = Path(source)
    if path.is_dir():
        path = path / "checkpoints" / "best.pt"
    if not path.exists():
        raise FileNotFoundError(f"init_low_level: {path} does not exist (pass a run directory with "
                                "checkpoints/best.pt, or a checkpoint file)")
    state = {k: v for k, v in _safe_load(path, "cpu")["agent"].items() if k.startswith(LOW_LEVEL_PREFIXES)}
    own = agent.state_dict()
    if not state:
        raise ValueError(f"init_low_level: {path} holds no low level ({', '.join(LOW_LEVEL_PREFIXES)})")
    for k, v in state.items():
        if k not in own or own[k].shape != v.shape:
            got = "absent here" if k not in own else f"{tuple(own[k].shape)} here"
            raise ValueError(f"init_low_level: {path}'s low level does not fit this env/algorithm ({k}: "
                             f"{tuple(v.shape)} there, {got}); transfer between envs with the same "
                             "observation and QP-parameter sizes")
    agent.load_state_dict(state, strict=False)
    return path


def load_checkpoint(path: Path, agent, cfg: TrainConfig, actors_only: bool = False) -> dict:
    """Restore a checkpoint into ``agent`` (and its optimisers and extra state). ``actors_only``:
    load just the acting networks — enough to act, and their inputs do not depend on the agent
    count when ``obs_neighbors`` is fixed, so a policy can be evaluated with other ``n_agents``."""
    payload = _safe_load(path, cfg.device)
    version = payload.get("version") if isinstance(payload, dict) else None
    if version != CHECKPOINT_VERSION:
        raise ValueError(f"{path}: checkpoint format {version} is not {CHECKPOINT_VERSION}")
    if payload.get("env") != cfg.env:
        raise ValueError(f"{path} was trained on {payload.get('env')!r}, not {cfg.env!r}; "
                         "evaluate it on its own env (or pass the matching run directory)")
    state = payload["agent"]
    if actors_only:
        state = {k: v for k, v in state.items() if k.startswith(agent.actor_prefixes)}
    else:  # written before the critics' return normalisers: fresh ones (the identity, as then)
        state = {**{k: v for k, v in agent.state_dict().items() if "_value_norm." in k}, **state}
    try:
        agent.load_state_dict(state, strict=not actors_only)
    except RuntimeError as err:
        raise ValueError(f"{path} does not fit this env/config (network shapes differ: a different observation "
                         f"size or algorithm? fix env_args.obs_neighbors to evaluate with another n_agents): "
                         f"{str(err).splitlines()[0]}") from err
    if actors_only:
        return payload
    for key, opt in agent.optimizers().items():
        opt.load_state_dict(_regrouped(payload[key], opt))
    if agent.extra_state():
        extra = path.with_name(f"state_{path.name}")
        if not extra.exists():
            raise FileNotFoundError(f"{extra} is missing: {path} cannot be resumed without its replay buffers")
        agent.load_extra_state(_safe_load(extra, cfg.device))
    return payload


class RunLogger:
    """CSV + TensorBoard (if installed) with the same namespaced scalars."""

    def __init__(self, run_dir: Path):
        self.path = run_dir / "progress.csv"
        self.fields: list[str] | None = None
        if self.path.exists():
            with self.path.open() as f:
                self.fields = next(csv.reader(f), None)
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(run_dir / "tb"))
        except ImportError:  # TensorBoard is optional
            self.tb = None

    def log(self, step: int, scalars: dict[str, float]) -> None:
        new = sorted(set(scalars) - set(self.fields or []))
        if self.fields is None or new:  # (re)write the header with the new columns
            rows = []
            if self.fields is not None:
                with self.path.open() as f:
                    rows = list(csv.DictReader(f))
            self.fields = ["env_steps", *sorted(set(self.fields or []) - {"env_steps"} | set(scalars))]
            with self.path.open("w", newline="") as f:
                w = csv.DictWriter(f, self.fields)
                w.writeheader()
                w.writerows(rows)
        row = [step] + [scalars.get(k, "") for k in self.fields[1:]]
        with self.path.open("a", newline="") as f:
            csv.writer(f).writerow(row)
        if self.tb is not None:
            for k, v in scalars.items():
                self.tb.add_scalar(k, v, step)

    def close(self):
        if self.tb is not None:
            self.tb.close()


def evaluate_agent(agent, cfg: TrainConfig, episodes: int, env_args: dict | None = None, keep_trajectories=False):
    """Greedy policy on the fixed evaluation seeds (``cfg.eval_seed``)."""
    args = {**env_arguments(cfg), **(env_args or {})}
    agent.eval()
    try:
        return run_episodes(cfg.env, episodes=episodes, seed=cfg.eval_seed, env_args=args, device=cfg.device,
                            batch=min(episodes, 64), keep_trajectories=keep_trajectories,
                            policy_obj=LearnedSkillPolicy(agent))
    finally:
        agent.train()


def train(cfg: TrainConfig | None = None, run_dir: str | Path = "runs/run", resume: bool = False,
          progress: bool = True) -> dict:
    """Train (or resume) a run; returns the final evaluation metrics."""
    run_dir = Path(run_dir)
    if resume:
        if not (run_dir / "config.yaml").exists():
            raise FileNotFoundError(f"{run_dir} is not a run directory (no config.yaml)")
        cfg = load_config(run_dir / "config.yaml")
    elif cfg is None:
        raise ConfigError("train() needs a config (or resume=True)")
    elif (run_dir / "checkpoints").exists() and any((run_dir / "checkpoints").glob("iter_*.pt")):
        raise FileExistsError(f"{run_dir} already holds a run; use --resume {run_dir} or another --run-dir")
    run_dir.mkdir(parents=True, exist_ok=True)
    save_config(cfg, run_dir / "config.yaml")
    env, skills, layer, agent = build(cfg)
    gen = torch.Generator().manual_seed(cfg.seed + 7)
    state = {"iteration": 0, "env_steps": 0, "best_reward": -float("inf"), "env": cfg.env}
    if resume and latest_checkpoint(run_dir) is not None:
        payload = load_checkpoint(latest_checkpoint(run_dir), agent, cfg)
        state = {k: payload[k] for k in ("iteration", "env_steps", "best_reward", "env")}
        gen.set_state(payload["generator"])
        torch.set_rng_state(payload["torch_rng"])
    elif cfg.init_low_level:  # skill transfer: another run's low level to start from
        transfer_low_level(cfg.init_low_level, agent)
    logger = RunLogger(run_dir)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.total_env_steps, initial=min(state["env_steps"], cfg.total_env_steps),
                   desc=f"{cfg.env} {cfg.algo}", unit="step")
    final = None  # the last iteration's evaluation: the final one (the same greedy episodes)
    try:
        while state["env_steps"] < cfg.total_env_steps:
            it = state["iteration"]
            start = time.perf_counter()
            env.reset(seed=cfg.seed * 1_000_003 + it)  # every iteration's episodes are reproducible
            agent.set_progress(state["env_steps"])
            batch, stats = collect(env, skills, layer, agent, cfg, gen)
            collect_s = time.perf_counter() - start
            stats.update(agent.update(batch, gen))
            steps = int(stats["train/env_steps"])  # episodes may end at different steps (MetaDrive)
            state["iteration"] = it + 1
            state["env_steps"] += steps
            elapsed = time.perf_counter() - start
            stats["charts/sps"] = steps / elapsed
            stats["charts/collect_sps"] = steps / collect_s
            stats["charts/iteration"] = state["iteration"]
            if hasattr(env, "worker_restarts"):  # MetaDrive workers replaced so far
                stats["charts/worker_restarts"] = env.worker_restarts
            last = state["env_steps"] >= cfg.total_env_steps
            is_best = False
            if (cfg.eval_every and state["iteration"] % cfg.eval_every == 0) or last:
                result = evaluate_agent(agent, cfg, cfg.eval_episodes)
                ev, final = result.metrics, result if last else None
                stats.update({f"eval/{k}": v for k, v in ev.items()})
                is_best = ev["reward"] > state["best_reward"]
                state["best_reward"] = max(state["best_reward"], ev["reward"])
            logger.log(state["env_steps"], stats)
            if state["iteration"] % cfg.checkpoint_every == 0 or last or is_best:
                save_checkpoint(run_dir, agent, {**state, "generator": gen.get_state(),
                                                 "torch_rng": torch.get_rng_state()}, cfg.keep_checkpoints, is_best)
            if bar is not None:
                bar.update(min(steps, max(cfg.total_env_steps - bar.n, 0)))
                bar.set_postfix(sps=f"{stats['charts/sps']:.0f}", reward=f"{stats['train/reward']:.3f}",
                                safety=f"{stats['train/safety_rate_exact']:.3f}")
    finally:
        if bar is not None:
            bar.close()
        logger.close()
        env.close()
    if final is None:  # resumed after the last iteration
        final = evaluate_agent(agent, cfg, cfg.eval_episodes)
    out = final.to_json()
    out["run"] = {"dir": str(run_dir), "config": to_dict(cfg), "iterations": state["iteration"],
                  "env_steps": state["env_steps"]}
    (run_dir / "eval.json").write_text(json.dumps(out, indent=2))
    return final.metrics
