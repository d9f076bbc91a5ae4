"""Typed run configuration: dataclasses with documented fields, YAML files, ``key=value`` overrides.

``load_config(path, overrides)`` starts from the defaults, applies a YAML file (optional)
and then command-line overrides such as ``ppo.lr_high=3e-4`` or ``env_args.n_agents=3``;
an unknown key fails with the list of valid ones. A run directory stores the resolved
config as ``config.yaml``, so ``eval`` and ``resume`` need only the run directory.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from .names import did_you_mean

#: values of ``TrainConfig.low_level_gradient``
LOW_LEVEL_GRADIENTS = ("score", "through_qp")
#: values of ``TrainConfig.low_level``
LOW_LEVELS = ("cbf-qp", "fixed")


class ConfigError(ValueError):
    """A config file or override names an unknown key or has a bad value."""


@dataclass
class PPOConfig:
    """Optimisation of both levels (MAPPO for skills, PPO for QP parameters).

    Attributes:
        lr_high, lr_low: Adam learning rates of the high- and low-level networks (actor and critic).
        gamma: discount per env step (a skill of ``k`` steps is discounted by ``γ^k``).
        gae_lambda: GAE λ (per decision for the high level, per step for the low level).
        clip: PPO ratio clip.
        epochs: passes over the collected data per update.
        minibatches: minibatches per pass.
        entropy_high, entropy_low: entropy bonus weights.
        value_coef: weight of the critics' losses.
        value_norm: the critics learn normalised returns ``(G − μ) / σ`` with running moments of
            every target seen (MAPPO's value normalisation); without it, MetaDrive's returns (in
            the hundreds) make the critics' loss ~10⁵.
        max_grad_norm: gradient clipping, of each network (actor, critic) on its own, so a
            critic's large gradient does not shrink its actor's step.
        anneal_lr: decay both learning rates linearly to 0 over ``total_env_steps``.
    """

    lr_high: float = 5e-4
    lr_low: float = 3e-4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip: float = 0.2
    epochs: int = 4
    minibatches: int = 4
    entropy_high: float = 0.01
    entropy_low: float = 0.0
    value_coef: float = 0.5
    value_norm: bool = True
    max_grad_norm: float = 1.0
    anneal_lr: bool = False


@dataclass
class OffPolicyConfig:
    """The off-policy variant (``hmarl-cbf-offpolicy``: QMIX over skills, SAC over QP parameters).

    The discount is ``ppo.gamma``; the high-level advantage in the revised low-level reward uses
    ``ppo.gae_lambda`` (shared with the on-policy variant, so both optimise the same objective).

    Attributes:
        lr_q: Adam learning rate of the skill utilities and the mixer.
        lr_actor, lr_critic, lr_alpha: SAC's learning rates (policy, twin critics, temperature).
        buffer_high: skill-level transitions kept (one per decision epoch of an env).
        buffer_low: agent-step transitions kept.
        batch_high, batch_low: minibatch sizes.
        updates_high, updates_low: gradient steps of each level per iteration (after warm-up).
            SAC needs many: with 64 / 32 steps per 32-env iteration of ``lidar-target`` (a replay
            ratio below 3) the QP-parameter policy did not improve in 250k env steps; with
            128 low-level steps per 16-env iteration (ratio ≈ 11) it did.
        warmup: transitions a buffer must hold before its level is updated.
        tau: Polyak rate of every target network.
        eps_start, eps_end, eps_decay_steps: ε-greedy skill exploration, linear in env steps.
        n_step_epochs: decision epochs per QMIX target (``n``-step returns over epochs; 1 is
            the one-epoch target of eq. ``qvalue_high_level``; more carries the small
            per-skill reward differences faster).
        mixer_embed: width of the QMIX mixing network.
        init_alpha: initial SAC temperature.
        target_entropy_per_dim: SAC's entropy target per QP parameter (of the unit-scale
            parameters; ``−2`` is a spread of about ``e^{-2} ≈ 0.14`` of each parameter's range).
        max_grad_norm: gradient clipping of every network.
    """

    lr_q: float = 5e-4
    lr_actor: float = 3e-4
    lr_critic: float = 3e-4
    lr_alpha: float = 1e-3
    buffer_high: int = 20_000
    buffer_low: int = 200_000
    batch_high: int = 256
    batch_low: int = 512
    updates_high: int = 64
    updates_low: int = 128
    warmup: int = 1000
    tau: float = 0.01
    eps_start: float = 1.0
    eps_end: float = 0.05
    eps_decay_steps: int = 100_000
    n_step_epochs: int = 4
    mixer_embed: int = 32
    init_alpha: float = 0.005
    target_entropy_per_dim: float = -2.0
    max_grad_norm: float = 10.0


@dataclass
class RewardConfig:
    """Rewards of both levels.

    Attributes:
        cbf_penalty: ``p`` of paper eq. ``stage_cost``: ``r_H = r_env + p Σ_i min(b_i, 0)`` over the
            true barrier values (clearances) of every agent.
        skill_switch_cost: skill regularisation: ``r_H −= c`` per agent that switched to a
            different skill this step (divided by the number of agents).
        revised_lambda: ``λ`` of eq. ``revised_low_reward``: ``r̃_L = λ A_H / N + (1 − λ) r_L``.
        c1, c2: intrinsic reward, LiDAR suite: ``r_L = −c1 ‖u‖² − c2 ‖v − v_des‖² / v_max² + c5 ·
            progress + c6 · at_goal`` (the appendix's control effort and reference-tracking terms); driving
            suite (the appendix's equation): ``r_L = −c1 ‖u‖² − c2 ((v − v_des)/v_des)²
            − c3 ((ψ − ψ_des)/π)² − c4 d²``.
        c3, c4: heading-tracking and lane-centring weights (driving suite).
        c5: progress bonus: decrease of the goal distance per step, in units of ``v_max·dt``
            (LiDAR suite).
        c6: goal bonus per step spent within the success radius ``2r`` of the goal (LiDAR suite):
            the env reward barely distinguishes a goal distance of 0.05 from 0.15, so without it
            agents drift off a reached goal (METRICS.md success is judged at the last step).
            Off by default; the demo config sets 0.1 (lidar-target: success 0.94 vs 0.89). On
            lidar-spread it made agents crowd the same goals (docs/results.md).
        infeasible_penalty: subtracted from ``r_L`` of an agent whose hard QP was infeasible
            this step (its controls came from the relaxed QP or the fallback), so the low level
            learns to avoid QP parameters that make the barriers conflict with the control
            bounds; the high level already pays for the violations through ``cbf_penalty``.
    """

    cbf_penalty: float = 1.0
    skill_switch_cost: float = 0.0
    revised_lambda: float = 0.5
    c1: float = 0.01
    c2: float = 0.1
    c3: float = 0.1
    c4: float = 0.01
    c5: float = 0.05
    c6: float = 0.0
    infeasible_penalty: float = 0.5


@dataclass
class NetworkConfig:
    """Network sizes.

    Attributes:
        hidden: width of the two hidden layers of every network.
        init_log_std: initial log standard deviation of the QP-parameter Gaussian (in the
            unconstrained space before squashing).
    """

    hidden: int = 64
    init_log_std: float = -1.0


@dataclass
class GroupingConfig:
    """Algorithm 1's ``Grouping`` flag (paper eq. ``policy_grouping``).

    Attributes:
        enabled: train the high level on group rewards with group-level critics.
        group_size: agents per group. Rule: at the start of every episode the agents are
            sorted by the angle of their start position around the arena centre and cut into
            consecutive groups of ``group_size`` (spatially contiguous sectors; the last group
            may be smaller). A group's reward is the sum of its members' rewards (the env's
            per-agent reward terms plus their CBF penalties); its critic sees the agent's
            observation and the mean observation of its group instead of the global state.
    """

    enabled: bool = False
    group_size: int = 2


@dataclass
class TrainConfig:
    """One training run.

    Attributes:
        env: registered env name.
        env_args: env arguments (validated by the env).
        algo: registered algorithm name (``hmarl-cbf``: on-policy, ``hmarl-cbf-offpolicy``).
        seed: seeds the envs, the networks and the sampling.
        num_envs: envs collected in parallel.
        total_env_steps: training length in env steps (one step of one multi-agent env); an
            iteration collects one episode of each of the ``num_envs`` envs.
        eval_every: evaluate every this many iterations (0: only at the end).
        eval_episodes: episodes per evaluation (fixed evaluation seeds).
        eval_seed: first evaluation seed (different from training seeds).
        checkpoint_every: iterations between checkpoints.
        keep_checkpoints: how many recent checkpoints to keep (plus ``best.pt``).
        device: torch device.
        threads: torch CPU threads (0: torch's default).
        low_level_gradient: how the low level learns. ``score``: the policy's action is the
            sampled QP parameters and the QP is part of the env (no gradient through it).
            ``through_qp`` (:mod:`hmarl_cbf.algos.through_qp`): gradients go through the QP's KKT
            backward. On-policy, a Gaussian over controls centred on the QP's solution
            ``u*(φ(o))`` (``network.init_log_std`` its initial log-std in units of the control
            box's half-width), each exploring sample certified by the CBFs before the env
            executes it; off-policy, SAC's critics take the certified control ``u*`` and the
            actor's loss differentiates ``Q(o, u*(φ(o)))`` through the QP.
        low_level: the low-level controller. ``cbf-qp``: the CBF-QP whose parameters the low
            level learns (the paper's method); ``fixed`` (the paper's "fixed low-level
            parameters" ablation): the same QP with every parameter at the upper bound of its
            box, ``φ = spec.phi_max`` (the paper: "the boundaries of the feasible space"),
            nothing learned at the low level (on-policy algorithms).
        constraint_dropout: the paper's "random constraint dropout" ablation, in training and
            evaluation: each agent's road-boundary rows (LiDAR: walls and obstacles) are left out
            of its QP with this probability, per agent and step; passed to the env as its
            ``constraint_dropout`` argument (0: never).
        init_low_level: skill transfer: a run directory (its ``best.pt``) or a checkpoint file
            whose low level (QP-parameter actor, low-level critic and its return normaliser)
            this run starts from; its env's observation and QP parameters must have this env's
            sizes. Empty: a fresh low level.
        freeze_low_level: the low level is not trained (on-policy algorithms): with
            ``init_low_level``, another run's skills executed as they are while a new high
            level learns.
    """

    env: str = "lidar-target"
    env_args: dict[str, Any] = field(default_factory=lambda: {"n_agents": 3})
    algo: str = "hmarl-cbf"
    seed: int = 0
    num_envs: int = 32
    total_env_steps: int = 200_000
    eval_every: int = 10
    eval_episodes: int = 32
    eval_seed: int = 10_000
    checkpoint_every: int = 10
    keep_checkpoints: int = 3
    device: str = "cpu"
    threads: int = 0
    low_level_gradient: str = "score"
    low_level: str = "cbf-qp"
    constraint_dropout: float = 0.0
    init_low_level: str = ""
    freeze_low_level: bool = False
    ppo: PPOConfig = field(default_factory=PPOConfig)
    offpolicy: OffPolicyConfig = field(default_factory=OffPolicyConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    grouping: GroupingConfig = field(default_factory=GroupingConfig)

    def validate(self) -> None:
        checks = [
            (self.num_envs >= 1, "num_envs must be >= 1"),
            (self.total_env_steps >= 1, "total_env_steps must be >= 1"),
            (0.0 <= self.reward.revised_lambda <= 1.0, "reward.revised_lambda must lie in [0, 1]"),
            (0.0 < self.ppo.gamma <= 1.0 and 0.0 <= self.ppo.gae_lambda <= 1.0,
             "need 0 < ppo.gamma <= 1 and 0 <= ppo.gae_lambda <= 1"),
            (self.ppo.epochs >= 1 and self.ppo.minibatches >= 1, "ppo.epochs and ppo.minibatches must be >= 1"),
            (self.keep_checkpoints >= 1, "keep_checkpoints must be >= 1"),
            (self.grouping.group_size >= 1, "grouping.group_size must be >= 1"),
            (0.0 <= self.constraint_dropout < 1.0, "constraint_dropout must lie in [0, 1)"),
            (min(self.offpolicy.buffer_high, self.offpolicy.buffer_low, self.offpolicy.batch_high,
                 self.offpolicy.batch_low) >= 1, "offpolicy buffer and batch sizes must be >= 1"),
            (0.0 < self.offpolicy.tau <= 1.0, "offpolicy.tau must lie in (0, 1]"),
            (self.offpolicy.n_step_epochs >= 1, "offpolicy.n_step_epochs must be >= 1"),
            (0.0 <= self.offpolicy.eps_end <= self.offpolicy.eps_start <= 1.0,
             "need 0 <= offpolicy.eps_end <= offpolicy.eps_start <= 1"),
        ]
        if self.low_level_gradient not in LOW_LEVEL_GRADIENTS:
            raise ConfigError(f"config: unknown low_level_gradient {self.low_level_gradient!r}"
                              f"{did_you_mean(self.low_level_gradient, LOW_LEVEL_GRADIENTS)} "
                              f"(choose one of: {', '.join(LOW_LEVEL_GRADIENTS)})")
        if self.low_level not in LOW_LEVELS:
            raise ConfigError(f"config: unknown low_level {self.low_level!r}{did_you_mean(self.low_level, LOW_LEVELS)} "
                              f"(choose one of: {', '.join(LOW_LEVELS)})")
        for ok, msg in checks:
            if not ok:
                raise ConfigError(f"config: {msg}")


def to_dict(cfg) -> dict[str, Any]:
    return dataclasses.asdict(cfg)


def _apply(obj, data: dict[str, Any], prefix: str = "") -> None:
    fields = {f.name: f for f in dataclasses.fields(obj)}
    for key, value in data.items():
        if key not in fields:
            raise ConfigError(f"unknown config key {prefix + key!r}{did_you_mean(key, fields, prefix)} "
                              f"(valid: {', '.join(sorted(fields))})")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current):
            if not isinstance(value, dict):
                raise ConfigError(f"config key {prefix + key!r} is a section; set {prefix}{key}.<field>=...")
            _apply(current, value, f"{prefix}{key}.")
        else:
            setattr(obj, key, _coerce(value, current, prefix + key))


def _coerce(value, current, name: str):
    if isinstance(current, dict):
        if not isinstance(value, dict):
            raise ConfigError(f"config key {name!r} must be a mapping")
        return dict(value)
    if isinstance(value, str) and not isinstance(current, str):
        try:
            value = yaml.safe_load(value)
        except yaml.YAMLError as err:
            raise ConfigError(f"config key {name!r}: cannot parse {value!r}") from err
    if isinstance(current, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"config key {name!r} must be true or false, got {value!r}")
        return value
    if isinstance(current, int | float) and isinstance(value, str):  # YAML 1.1 reads "1e-3" as a string
        try:
            value = float(value)
        except ValueError:
            pass
    if isinstance(current, int) and not isinstance(current, bool):
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        if not isinstance(value, int):
            raise ConfigError(f"config key {name!r} must be an integer, got {value!r}")
        return value
    if isinstance(current, float):
        if not isinstance(value, int | float) or isinstance(value, bool):
            raise ConfigError(f"config key {name!r} must be a number, got {value!r}")
        return float(value)
    return value


def parse_overrides(pairs: list[str] | None) -> dict[str, Any]:
    """``["ppo.lr_high=1e-3", "env_args.n_agents=3"]`` -> nested dict."""
    out: dict[str, Any] = {}
    for pair in pairs or []:
        if "=" not in pair:
            raise ConfigError(f"override {pair!r} must look like key=value")
        key, value = pair.split("=", 1)
        parts = key.strip().split(".")
        node = out
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = value.strip()
    return out


def load_config(path: str | Path | None = None, overrides: list[str] | dict | None = None) -> TrainConfig:
    """Defaults ← YAML file ← overrides; validated."""
    cfg = TrainConfig()
    if path is not None:
        try:
            data = yaml.safe_load(Path(path).read_text()) or {}
        except yaml.YAMLError as err:
            mark = getattr(err, "problem_mark", None)
            where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
            problem = getattr(err, "problem", None) or str(err).splitlines()[0]
            raise ConfigError(f"{path}: not valid YAML{where} ({problem}); fix the file") from None
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: the config file must be a mapping")
        try:
            _apply(cfg, data)
        except ConfigError as err:
            raise ConfigError(f"{path}: {err}") from None
    over = overrides if isinstance(overrides, dict) else parse_overrides(overrides)
    if "env_args" in over:
        cfg.env_args = {**cfg.env_args, **over.pop("env_args")}
    _apply(cfg, over)
    cfg.validate()
    return cfg


def save_config(cfg: TrainConfig, path: str | Path) -> None:
    Path(path).write_text(yaml.safe_dump(to_dict(cfg), sort_keys=False))
