"""``hmarl sweep``: a grid of training runs, one Ray Tune trial per (env, algorithm, seed).

Each trial is an ordinary :func:`~hmarl_cbf.train.train` run in ``OUT/<env>_<algo>/seed_<s>/``
(config, checkpoints, ``progress.csv``, ``eval.json`` at the end), so ``hmarl eval`` and
``hmarl report`` read a sweep's runs as they read any other. ``OUT/sweep.json`` keeps the
grid and the overrides; ``hmarl sweep --resume OUT`` runs it again, skipping the trials that
finished (an ``eval.json``) and resuming the others from their last checkpoints.

A trial reserves the CPUs its run uses (a placement group: one for the trainer and one per
MetaDrive env worker; LiDAR envs run in the trainer's own process), so trials cannot starve
each other; by default Ray is local, with this machine's cores (``--ray-address`` joins a
cluster), and runs as many trials at once as those CPUs allow.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from .config import load_config
from .envs.registry import get_env_entry

SWEEP_FILE = "sweep.json"


@dataclass
class SweepSpec:
    """A grid of runs.

    Attributes:
        envs, algos, seeds: the grid (every combination is one trial).
        overrides: ``KEY=VALUE`` config overrides for every trial (``env_args.K=V`` included).
        config: a config file every trial starts from (empty: the defaults).
    """

    envs: list[str]
    algos: list[str]
    seeds: list[int]
    overrides: list[str] = field(default_factory=list)
    config: str = ""

    def trials(self) -> list[dict]:
        """``[{"env", "algo", "seed", "run_dir"}]`` (``run_dir`` relative to the sweep's folder)."""
        return [{"env": e, "algo": a, "seed": s, "run_dir": f"{e}_{a}/seed_{s}"}
                for e in self.envs for a in self.algos for s in self.seeds]

    def trial_config(self, trial: dict):
        """The resolved :class:`~hmarl_cbf.config.TrainConfig` of one trial (bad keys fail here)."""
        over = [*self.overrides, f"env={trial['env']}", f"algo={trial['algo']}", f"seed={trial['seed']}"]
        return load_config(self.config or None, over)


def _cpus(cfg) -> int:
    """CPUs a run uses: its trainer, plus one per MetaDrive env worker."""
    return 1 + (cfg.num_envs if get_env_entry(cfg.env).suite == "metadrive" else 0)


def _run_trial(params: dict) -> None:
    """One trial (in a Ray worker): train, or resume a run directory that has checkpoints."""
    from .train import latest_checkpoint, train

    run_dir = Path(params["out"]) / params["trial"]["run_dir"]
    if (run_dir / "eval.json").exists():
        return
    spec = SweepSpec(**params["spec"])
    if run_dir.exists() and latest_checkpoint(run_dir) is not None:
        train(run_dir=run_dir, resume=True, progress=False)
    else:
        train(spec.trial_config(params["trial"]), run_dir, progress=False)


def run_sweep(spec: SweepSpec | None, out: str | Path, resume: bool = False, address: str = "") -> list[dict]:
    """Run (or, with ``resume``, continue) the sweep in ``out``; returns its trials, each with
    ``status`` (``done`` when its ``eval.json`` exists)."""
    from .envs.metadrive.ray_pool import init_ray

    out = Path(out).resolve()
    path = out / SWEEP_FILE
    if resume:
        if not path.exists():
            raise FileNotFoundError(f"{out} is not a sweep directory (no {SWEEP_FILE}); start one with --out")
        spec = SweepSpec(**json.loads(path.read_text()))
    elif spec is None:
        raise ValueError("run_sweep needs a SweepSpec (or resume=True)")
    elif path.exists():
        raise FileExistsError(f"{out} already holds a sweep; use hmarl sweep --resume {out} or another --out")
    trials = spec.trials()
    cpus = {t["run_dir"]: _cpus(spec.trial_config(t)) for t in trials}  # every trial's config checked first
    out.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(vars(spec), indent=2))
    todo = [t for t in trials if not (out / t["run_dir"] / "eval.json").exists()]
    if todo:
        init_ray(address)
        from ray import tune

        for need in sorted({cpus[t["run_dir"]] for t in todo}):
            group = [t for t in todo if cpus[t["run_dir"]] == need]
            trainable = tune.with_resources(_run_trial, tune.PlacementGroupFactory([{"CPU": 1}] * need))
            tuner = tune.Tuner(trainable, param_space={"trial": tune.grid_search(group), "out": str(out),
                                                       "spec": vars(spec)},
                               run_config=tune.RunConfig(name="hmarl_sweep", storage_path=str(out / "ray"),
                                                         verbose=0))
            results = tuner.fit()
            errors = [r.error for r in results if r.error is not None]
            if errors:
                raise RuntimeError(f"{len(errors)} sweep trial(s) failed; the first: {errors[0]}")
    return [{**t, "status": "done" if (out / t["run_dir"] / "eval.json").exists() else "unfinished"}
            for t in trials]
