"""``hmarl verify-install``: what is installed, and does the core work on this machine."""

from __future__ import annotations

import importlib.util
import platform

from rich.console import Console
from rich.markup import escape
from rich.table import Table

from .machine import declared_extras, version

#: Installed by ``make bench`` outside the extras (qpth 0.0.18 declares numpy<2, so it goes in with --no-deps).
BENCH_NO_DEPS = ("qpth",)


def _check_qp() -> str:
    import torch

    from .qp import solve_qp

    # min ½‖a‖² − a₀ − a₁  s.t. a₀ + a₁ ≤ 1  ->  a = (½, ½), λ = ½
    H = torch.eye(2, dtype=torch.float64)
    F = -torch.ones(2, dtype=torch.float64)
    sol = solve_qp(H, F, torch.ones(1, 2, dtype=torch.float64), torch.ones(1, dtype=torch.float64))
    err = float((sol.x - 0.5).abs().max() + (sol.lam - 0.5).abs().max())
    if err > 1e-12:
        raise RuntimeError(f"QP solve off by {err:.1e}")
    return "exact on a known problem"


def _check_safety() -> str:
    import torch

    from .examples.safety_filter import two_agent_head_on

    layer, inputs, u_nom = two_agent_head_on()
    u, info = layer.certify(inputs, u_nom)
    if not torch.isfinite(u).all() or bool(info.infeasible.any()):
        raise RuntimeError("safety filter returned an unusable control")
    return "certify() filters a head-on approach"


def _check_envs() -> str:
    import torch

    from .envs import env_names, make_env

    names = env_names("lidar")
    for name in names:
        env = make_env(name, num_envs=2, n_agents=3)
        skills, layer = env.make_skills(), env.make_safety_layer()
        skills.start(env, torch.zeros(2, 3, dtype=torch.long))
        u, _ = layer(env.safety_inputs(skills.clf_targets()), layer.spec.default())
        res = env.step(u)
        if not torch.isfinite(res.obs).all():
            raise RuntimeError(f"{name}: non-finite observation")
    return f"{', '.join(names)}: one safe step each"


def _check_metadrive() -> str:
    """One short episode of the real MetaDrive (only when the extra is installed)."""
    import torch

    from .envs import make_env
    from .envs.metadrive.assets import require_assets

    mode = require_assets()
    env = make_env("metadrive-intersection", processes=False, n_agents=4, max_steps=3)
    try:
        skills, layer = env.make_skills(), env.make_safety_layer()
        skills.start(env, torch.zeros(1, 4, dtype=torch.long))
        u, _ = layer(env.safety_inputs(skills.clf_targets()), layer.spec.default())
        res = env.step(u)
        if not torch.isfinite(res.obs).all():
            raise RuntimeError("metadrive-intersection: non-finite observation")
    finally:
        env.close()
    return f"metadrive-intersection: one safe step (assets: {mode})"


def verify_install() -> bool:
    """Print a table of versions and self-checks; return True when the core works."""
    console = Console()
    table = Table(title="hmarl-cbf installation")
    table.add_column("component")
    table.add_column("status")
    table.add_column("detail")
    ok = True
    table.add_row("python", "ok", platform.python_version())
    for dist in ("hmarl-cbf", "torch", "numpy", "numba", "pyyaml", "rich", "gymnasium", "pettingzoo", "matplotlib",
                 "tqdm", "tensorboard"):
        v = version(dist)
        ok &= v is not None
        table.add_row(dist, "ok" if v else "MISSING", v or "pip install -e .")
    for name, check in (("qp solver", _check_qp), ("safety layer", _check_safety), ("lidar envs", _check_envs)):
        try:
            table.add_row(name, "ok", check())
        except Exception as err:  # noqa: BLE001 - reported, not raised
            ok = False
            table.add_row(name, "FAILED", str(err))
    for extra, dists in declared_extras().items():  # exactly the extras pyproject.toml declares
        found = {d: version(d) for d in dists}
        missing = [d for d, v in found.items() if v is None]
        detail = ", ".join(f"{d} {v}" for d, v in found.items() if v)
        table.add_row(f"extra {extra}", "ok" if not missing else "not installed",
                      detail if not missing else escape(f"missing {', '.join(missing)}: pip install -e '.[{extra}]'"))
    for dist in BENCH_NO_DEPS:
        v = version(dist)
        table.add_row(dist, "ok" if v else "not installed", v or "make bench (installs it with --no-deps)")
    if importlib.util.find_spec("metadrive") is not None:  # the extra is installed: it must work
        try:
            table.add_row("driving suite", "ok", _check_metadrive())
        except Exception as err:  # noqa: BLE001 - reported, not raised
            ok = False
            table.add_row("driving suite", "FAILED", str(err)[:200])
    console.print(table)
    console.print("[green]core OK[/green]" if ok else "[red]core BROKEN[/red]")
    return ok
