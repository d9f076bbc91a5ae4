"""The backends of the driving suite on the real MetaDrive: the local worker processes and Ray
actors (``backend=ray``, a local Ray with 2 CPUs). An env steps to the same numbers on both, a
worker that dies is one clear error on both (one line from the command line), and without Ray
the Ray backend fails with one line that says how to install it."""

import re
import sys

import numpy as np
import pytest
import torch

from hmarl_cbf import cli
from hmarl_cbf.envs import EnvArgumentError, make_env
from hmarl_cbf.envs.metadrive.pool import WORKER_DIED, WorkerError
from hmarl_cbf.envs.metadrive.ray_pool import (
    RAY_ADDRESS_VARIABLE,
    RAY_MISSING,
    RAY_WORKER_DIED,
    RayMissingError,
    init_ray,
)


@pytest.fixture(scope="module")
def local_ray():
    ray = init_ray(num_cpus=2)
    yield ray
    ray.shutdown()


def test_a_ray_env_steps_to_the_same_numbers_as_the_local_pool(local_ray):
    """Merging, seed 3, 200 steps of the same controls (full throttle, random steering: vehicles
    leave the road and respawn): observations, rewards, alive masks, respawns and every feature
    array agree."""
    envs = {b: make_env("metadrive-merging", num_envs=1, seed=3, backend=b) for b in ("local", "ray")}
    try:
        gen = torch.Generator().manual_seed(0)
        lo, hi = envs["local"].model.control_bounds()
        respawns = 0
        for _ in range(200):
            u = lo + (hi - lo) * torch.rand(1, envs["local"].n_agents, 2, generator=gen)
            u[..., 1] = hi[1]
            res = {b: env.step(u) for b, env in envs.items()}
            for name in ("obs", "reward", "done"):
                assert torch.equal(getattr(res["local"], name), getattr(res["ray"], name)), name
            assert torch.equal(envs["local"].alive, envs["ray"].alive)
            assert torch.equal(envs["local"].respawned, envs["ray"].respawned)
            respawns += int(envs["local"].respawned.sum())
            for key, value in envs["local"]._np.items():
                assert np.array_equal(value, envs["ray"]._np[key], equal_nan=True), key
        assert respawns > 0  # the comparison covered respawns
    finally:
        for env in envs.values():
            env.close()


def test_a_ray_worker_that_dies_is_one_clear_error(local_ray):
    env = make_env("metadrive-merging", num_envs=1, seed=0, backend="ray")
    try:
        local_ray.kill(env.pool._actors[0])
        with pytest.raises(WorkerError, match=re.escape(RAY_WORKER_DIED)):
            env.step(torch.zeros(1, env.n_agents, 2))
    finally:
        env.close()


def test_a_local_worker_that_is_killed_is_one_clear_error():
    env = make_env("metadrive-merging", num_envs=1, seed=0)
    try:
        env.pool._procs[0].kill()
        env.pool._procs[0].join()
        with pytest.raises(WorkerError, match=re.escape(WORKER_DIED)):
            env.step(torch.zeros(1, env.n_agents, 2))
    finally:
        env.close()


def test_the_command_line_reports_a_worker_error_in_one_line(monkeypatch, capsys):
    def fails(args):
        raise WorkerError("a MetaDrive worker failed:\nTraceback (most recent call last):\n  File ...\nValueError: bad")

    monkeypatch.setattr(cli, "_cmd_rollout", fails)
    assert cli.main(["rollout", "--env", "metadrive-merging"]) == 2
    err = capsys.readouterr().err
    assert err == "hmarl: error: a MetaDrive worker failed: ValueError: bad\n"


@pytest.mark.parametrize("command", ["rollout", "train", "eval", "bench"])
def test_ray_address_on_the_command_line_reaches_the_ray_backend(command, monkeypatch):
    """``--ray-address`` sets the address the Ray backend joins (not stored in a run's config)."""
    import os

    monkeypatch.delenv(RAY_ADDRESS_VARIABLE, raising=False)
    seen = {}
    fn = {"rollout": "_cmd_rollout", "train": "_cmd_train", "eval": "_cmd_eval", "bench": "_cmd_bench_env"}[command]
    monkeypatch.setattr(cli, fn, lambda args: seen.setdefault("address", os.environ.get(RAY_ADDRESS_VARIABLE)) and 0)
    argv = {"rollout": ["rollout", "--env", "metadrive-merging"], "train": ["train", "--env", "metadrive-merging"],
            "eval": ["eval", "runs/x"], "bench": ["bench", "env", "--env", "metadrive-merging"]}[command]
    try:
        cli.main([*argv, "--ray-address", "10.0.0.1:6379"])
    finally:
        address = os.environ.pop(RAY_ADDRESS_VARIABLE, None)
    assert seen["address"] == address == "10.0.0.1:6379"


def test_without_ray_the_backend_says_how_to_install_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(RayMissingError, match="pip install") as err:
        make_env("metadrive-merging", num_envs=1, backend="ray")
    assert str(err.value) == RAY_MISSING and "\n" not in RAY_MISSING
    assert isinstance(err.value, EnvArgumentError)  # the CLI prints it as one line


def test_backend_arguments_are_checked():
    with pytest.raises(EnvArgumentError, match="did you mean 'ray'"):
        make_env("metadrive-merging", backend="rey")
    with pytest.raises(EnvArgumentError, match="processes=false"):
        make_env("metadrive-merging", backend="ray", processes=False)


def _kill_worker(env, k: int = 0) -> None:
    if env.cfg.backend == "ray":
        import ray

        ray.kill(env.pool._actors[k])
    else:
        env.pool._procs[k].kill()
        env.pool._procs[k].join()


@pytest.mark.parametrize("backend", ["local", "ray"])
def test_a_worker_that_dies_is_replaced_and_its_episode_truncated(backend, request):
    """With ``restart_workers`` (training), the step after env 0's worker died truncates env
    0's episode (over, no vehicle), env 1 drives on, the restart is counted, and the next
    reset starts a full episode on the new worker."""
    if backend == "ray":
        request.getfixturevalue("local_ray")
    env = make_env("metadrive-merging", num_envs=2, seed=1, backend=backend, restart_workers=True)
    try:
        zero = torch.zeros(2, env.n_agents, 2)
        for _ in range(3):
            env.step(zero)
        alive_before = env.alive[1].clone()
        _kill_worker(env, 0)
        res = env.step(zero)
        assert env.worker_restarts == 1
        assert bool(res.done[0]) and not bool(res.done[1])
        assert not env.alive[0].any() and torch.equal(env.alive[1], alive_before)
        res = env.step(zero)  # the truncated episode stays over; the other goes on
        assert bool(res.done[0]) and not env.alive[0].any() and env.alive[1].any()
        env.reset(seed=5)
        assert env.alive[0].any() and env.alive[1].any()
        assert not env.step(zero).done.any()
    finally:
        env.close()


def test_training_goes_on_when_a_worker_dies(tmp_path, monkeypatch):
    """A worker killed before the second iteration's collection: the run finishes, and
    progress.csv counts the restart (``charts/worker_restarts``: 0, then 1)."""
    import csv

    from hmarl_cbf import train as train_module
    from hmarl_cbf.config import load_config

    real = train_module.collect
    calls = []

    def collect(env, *args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            _kill_worker(env, 0)
        return real(env, *args, **kwargs)

    monkeypatch.setattr(train_module, "collect", collect)
    cfg = load_config(overrides=["env=metadrive-merging", "num_envs=1", "env_args.max_steps=8", "env_args.n_agents=3",
                                 "total_env_steps=48", "eval_every=0", "eval_episodes=1", "checkpoint_every=1",
                                 "ppo.epochs=1", "ppo.minibatches=2"])
    train_module.train(cfg, tmp_path / "run", progress=False)
    rows = list(csv.DictReader((tmp_path / "run" / "progress.csv").open()))
    restarts = [int(float(r["charts/worker_restarts"])) for r in rows]
    assert len(calls) >= 3 and restarts[0] == 0 and restarts[1:] == [1] * (len(rows) - 1)


def test_the_env_benchmark_measures_ray_beside_the_local_pool(tmp_path, local_ray):
    """``bench env --env-arg backend=ray``: every record names its backend, each Ray record has
    its local partner from the same run, and the Ray overhead and speedup share are reported."""
    import json

    out = tmp_path / "bench.json"
    assert cli.main(["bench", "env", "--env", "metadrive-merging", "--steps", "3", "--processes", "1", "2",
                     "--repeats", "1", "--modes", "raw", "--env-arg", "n_agents=4", "--env-arg", "backend=ray",
                     "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    pairs = {(r["backend"], r["processes"]) for r in result["records"]}
    assert pairs == {("local", 1), ("ray", 1), ("local", 2), ("ray", 2)}
    for p in (1, 2):
        local, ray = (next(r["env_steps_per_s"] for r in result["records"] if r["backend"] == b and r["processes"] == p)
                      for b in ("local", "ray"))
        assert result["ratios"][f"ray_overhead_raw_{p}_workers"] == pytest.approx(local / ray - 1.0)
    assert result["ratios"]["ray_speedup_share_raw"] > 0.0


def test_training_gives_the_same_progress_on_both_backends(tmp_path, local_ray):
    """The same tiny merging run (seed 0, two iterations) on the local pool and on Ray actors:
    ``progress.csv`` agrees in every column but the wall-clock ones (``*sps*``, ``*_ms``)."""
    import csv

    from hmarl_cbf.config import load_config
    from hmarl_cbf.train import train

    rows = {}
    for backend in ("local", "ray"):
        cfg = load_config(overrides=["env=metadrive-merging", "num_envs=1", "env_args.max_steps=8",
                                     "env_args.n_agents=3", f"env_args.backend={backend}", "total_env_steps=32",
                                     "eval_every=0", "eval_episodes=1", "checkpoint_every=1", "ppo.epochs=1",
                                     "ppo.minibatches=2"])
        train(cfg, tmp_path / backend, progress=False)
        rows[backend] = list(csv.DictReader((tmp_path / backend / "progress.csv").open()))
    assert len(rows["local"]) == len(rows["ray"]) >= 2
    for a, b in zip(rows["local"], rows["ray"], strict=True):
        clock = {k for k in a if "sps" in k or k.endswith("_ms")}
        assert {k: v for k, v in a.items() if k not in clock} == {k: v for k, v in b.items() if k not in clock}
